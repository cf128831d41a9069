"""Idle connections at the connection limit against a real sea-serve on loopback: memory
per idle connection, open descriptors, connections beyond --max-connections turned away, the
idle (slow) ones closed by the first-bytes deadline, and the server serving afterwards.

    python3 tests/load/idle.py BIN RESULTS_CSV      (IDLE_CONNECTIONS=10000 by default)
"""

import json
import os
import resource
import socket
import subprocess
import sys
import time
import urllib.request

N = int(os.environ.get("IDLE_CONNECTIONS", "10000"))
TIMEOUT_S = 60
HTTP, GRPC = ("127.0.0.1", 18090), ("127.0.0.1", 18091)


def rss_mib(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def get(path: str) -> int:
    try:
        return urllib.request.urlopen(f"http://{HTTP[0]}:{HTTP[1]}{path}", timeout=5).status
    except urllib.error.HTTPError as e:
        return e.code
    except OSError:
        return 0


def main(binary: str, out: str) -> None:
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    log = open(out + ".server.log", "w")
    server = subprocess.Popen(
        [binary, "serve", "--http-addr", f"{HTTP[0]}:{HTTP[1]}", "--grpc-addr", f"{GRPC[0]}:{GRPC[1]}",
         "--max-connections", str(N), "--header-read-timeout-s", str(TIMEOUT_S), "--log-format", "json"],
        stderr=log)
    try:
        for _ in range(300):
            if get("/readyz") == 200:
                break
            time.sleep(0.1)
        limit = next((json.loads(l)["fields"].get("limit") for l in open(out + ".server.log")
                      if "open-files limit" in l), None)
        time.sleep(1)
        before, fds_before = rss_mib(server.pid), fds(server.pid)
        socks, t0 = [], time.monotonic()
        for _ in range(N):
            socks.append(socket.create_connection(HTTP))
        opened_s = time.monotonic() - t0
        time.sleep(2)
        held, fds_held = rss_mib(server.pid), fds(server.pid)
        # At the limit: a further connection is answered 503 at once.
        extra = socket.create_connection(HTTP, timeout=5)
        extra.sendall(b"GET /readyz HTTP/1.1\r\nHost: x\r\n\r\n")
        turned_away = extra.recv(64).split(b" ")[1].decode()
        extra.close()
        # The idle ones send nothing: the first-bytes deadline closes them.
        deadline = time.monotonic() + TIMEOUT_S + 30
        while fds(server.pid) > fds_before + 10 and time.monotonic() < deadline:
            time.sleep(0.5)
        closed_after_s = time.monotonic() - t0
        closed = 0
        for s in socks:
            s.settimeout(1)
            try:
                closed += s.recv(1) == b""
            except OSError:
                closed += 1
            s.close()
        after = rss_mib(server.pid)
        serving = get("/readyz")
        row = {
            "connections": N, "open_files_limit": limit, "opened_in_s": round(opened_s, 2),
            "rss_before_mib": round(before, 1), "rss_held_mib": round(held, 1),
            "kib_per_idle_connection": round((held - before) * 1024 / N, 2),
            "fds_before": fds_before, "fds_held": fds_held, "beyond_limit_status": turned_away,
            "closed_by_server": closed, "all_closed_after_s": round(closed_after_s, 1),
            "rss_after_mib": round(after, 1), "readyz_after": serving,
        }
        with open(out, "w") as f:
            f.write(",".join(row) + "\n" + ",".join(str(v) for v in row.values()) + "\n")
        print(json.dumps(row, indent=1))
        assert turned_away == "503" and closed == N and serving == 200, row
    finally:
        server.terminate()
        server.wait()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
