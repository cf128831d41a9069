"""What the Python client library costs: a 30 fps camera stream of a 640x480 numpy RGB frame
through `sea_client.Client.stream` against the same stream written by hand on grpcio (a
PredictRequest with a RawImage), same server, same run, interleaved A/B rounds.

Per frame it reports the client-side overhead — the time the client spends building the
request from the numpy frame and turning the answer into something usable (perf_counter
around exactly that code: sea_client's conversion functions, and the hand-written
equivalent) — and the end-to-end latency from the frame handed to the client to its answer
in the caller's hands; p50 / p99 over every frame after each stream's warm-up; and the
client process's CPU time per frame (all its threads, grpcio's included; median over streams).

    pip install --target /tmp/sea-client clients/python      # or into a venv
    PYTHONPATH=/tmp/sea-client python bench/python_client.py [--addr HOST:PORT | --binary PATH]
        [--image IMG] [--frames 150] [--fps 30] [--rounds 3] [--warmup 5]

Without --addr it starts `sea-serve serve` on models/sea-tiny (target/release/sea-serve if
built, else target/debug/sea-serve) on free ports and stops it at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import grpc
import numpy as np
from PIL import Image

import sea_client
from sea_client import _convert
from sea_client._pb import affordance_pb2 as pb
from sea_client._pb import affordance_pb2_grpc as pb_grpc

REPO = Path(__file__).resolve().parents[1]


def start_server(binary: Path) -> tuple[subprocess.Popen, str, str]:
    """`sea-serve serve` on free ports: (process, grpc addr, http addr) once ready."""
    proc = subprocess.Popen(
        [str(binary), "serve", "--model", str(REPO / "models" / "sea-tiny"), "--http-addr", "127.0.0.1:0",
         "--grpc-addr", "127.0.0.1:0", "--log-format", "json"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ, SEA_ORT_SPINNING="false"))
    addrs: dict[str, str] = {}

    def read() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            try:
                fields = json.loads(line).get("fields", {})
            except ValueError:
                continue
            if "grpc_addr" in fields and not addrs:
                addrs.update(grpc=fields["grpc_addr"], http=fields["http_addr"])

    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if addrs:
            try:
                with urllib.request.urlopen(f"http://{addrs['http']}/readyz", timeout=2) as r:
                    if r.status == 200:
                        return proc, addrs["grpc"], addrs["http"]
            except OSError:
                pass
        time.sleep(0.1)
    proc.kill()
    raise SystemExit(f"{binary} did not become ready")


def paced(frame: np.ndarray, n: int, fps: float, sent: dict[int, float]):
    """`n` copies of `frame` at `fps`, recording when each was handed over."""
    start = time.perf_counter() + 0.05
    for i in range(n):
        time.sleep(max(0.0, start + i / fps - time.perf_counter()))
        sent[i] = time.perf_counter()
        yield frame


def run_library(client: sea_client.Client, frame: np.ndarray, n: int, fps: float) -> list[tuple[float, float]]:
    """(overhead ms, end-to-end ms) per frame through sea_client.Client.stream."""
    build: dict[int, float] = {}
    parse: dict[int, float] = {}
    sent: dict[int, float] = {}
    real_request, real_answer = _convert.stream_request, _convert.stream_answer

    def timed_request(index, item, opts, **kw):
        t = time.perf_counter()
        req = real_request(index, item, opts, **kw)
        build[index] = time.perf_counter() - t
        return req

    def timed_answer(r):
        t = time.perf_counter()
        a = real_answer(r)
        parse[r.frame_id] = time.perf_counter() - t
        return a

    _convert.stream_request, _convert.stream_answer = timed_request, timed_answer
    out = []
    try:
        for a in client.stream(paced(frame, n, fps, sent), timeout=n / fps + 60):
            now = time.perf_counter()
            if not a.ok:
                raise SystemExit(f"frame {a.frame_id}: {a.error}")
            top = a.answer.intentions[0]
            _ = (top.caption, top.score, top.heatmap.peak)  # what a controller reads
            out.append(((build[a.frame_id] + parse[a.frame_id]) * 1e3, (now - sent[a.frame_id]) * 1e3))
    finally:
        _convert.stream_request, _convert.stream_answer = real_request, real_answer
    return out


def run_grpcio(stub, frame: np.ndarray, n: int, fps: float) -> list[tuple[float, float]]:
    """The same stream written by hand on grpcio."""
    build: dict[int, float] = {}
    sent: dict[int, float] = {}
    h, w = frame.shape[:2]

    def requests():
        for i, f in enumerate(paced(frame, n, fps, sent)):
            t = time.perf_counter()
            # Fields set in place: PredictRequest(raw=RawImage(data=...)) would copy the
            # pixels twice (the RawImage, then the request's copy of it).
            req = pb.PredictRequest(frame_id=i)
            req.raw.width, req.raw.height, req.raw.pixel_format = w, h, pb.PIXEL_FORMAT_RGB8
            req.raw.data = np.ascontiguousarray(f).tobytes()
            build[i] = time.perf_counter() - t
            yield req

    out = []
    for r in stub.PredictStream(requests(), timeout=n / fps + 60):
        t = time.perf_counter()
        if r.HasField("error"):
            raise SystemExit(f"frame {r.frame_id}: {r.error.code}")
        # What a controller reads (sea_client converts every prediction, heatmap bytes too).
        _ = [(p.caption, p.score, p.action, p.object, p.heatmap.data, p.heatmap.peak.x, p.heatmap.peak.y)
             for p in r.predictions]
        now = time.perf_counter()
        out.append(((build[r.frame_id] + now - t) * 1e3, (now - sent[r.frame_id]) * 1e3))
    return out


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--addr", help="a running server's gRPC address (default: start one)")
    ap.add_argument("--binary", type=Path, help="the sea-serve to start (default: release if built, else debug)")
    ap.add_argument("--image", type=Path, default=REPO / "models" / "sea-tiny" / "golden" / "case0.jpg")
    ap.add_argument("--frames", type=int, default=150, help="frames per client, over all rounds")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=5, help="frames per stream left out of the figures")
    a = ap.parse_args()

    with Image.open(a.image) as im:
        frame = np.asarray(im.convert("RGB").resize((640, 480), Image.LANCZOS))
    proc, label = None, a.addr
    addr = a.addr
    if addr is None:
        binary = a.binary or next((p for p in (REPO / "target" / "release" / "sea-serve",
                                               REPO / "target" / "debug" / "sea-serve") if p.exists()), None)
        if binary is None:
            raise SystemExit("no sea-serve binary: cargo build --release --bin sea-serve")
        proc, addr, _ = start_server(binary)
        label = str(binary.relative_to(REPO) if binary.is_relative_to(REPO) else binary)
    try:
        client = sea_client.Client(addr, timeout=30)
        stub = pb_grpc.AffordanceStub(grpc.insecure_channel(addr, options=[("grpc.max_receive_message_length", -1)]))
        per = max(a.frames // a.rounds, 1)
        results: dict[str, list[tuple[float, float]]] = {"sea_client": [], "grpcio": []}
        cpu: dict[str, list[float]] = {"sea_client": [], "grpcio": []}  # client CPU ms per frame, per stream
        runs = {"sea_client": lambda: run_library(client, frame, per + a.warmup, a.fps),
                "grpcio": lambda: run_grpcio(stub, frame, per + a.warmup, a.fps)}
        for r in range(a.rounds):
            for name in (("sea_client", "grpcio") if r % 2 == 0 else ("grpcio", "sea_client")):
                start = time.process_time()
                rows = runs[name]()
                cpu[name].append((time.process_time() - start) * 1e3 / len(rows))
                results[name] += rows[a.warmup:]
        client.close()
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()

    print(f"server: {label}; 640x480 RGB numpy frame ({a.image.name}), {a.fps:g} fps, "
          f"{a.rounds} interleaved rounds of {per} frames per client (+{a.warmup} warm-up each); "
          f"Python {sys.version.split()[0]}, grpcio {grpc.__version__}\n")
    print("| client | frames | overhead p50 ms | overhead p99 ms | end-to-end p50 ms | end-to-end p99 ms "
          "| client CPU ms/frame |")
    print("|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        over, e2e = [o for o, _ in rows], [e for _, e in rows]
        print(f"| {name} | {len(rows)} | {pct(over, 0.5):.3f} | {pct(over, 0.99):.3f} | "
              f"{statistics.median(e2e):.1f} | {pct(e2e, 0.99):.1f} | {statistics.median(cpu[name]):.2f} |")
    lib, raw = ([o for o, _ in results[k]] for k in ("sea_client", "grpcio"))
    print(f"\nsea_client overhead over hand-written grpcio: p50 {pct(lib, 0.5) - pct(raw, 0.5):+.3f} ms "
          f"(target <= 0.5 ms)")


if __name__ == "__main__":
    main()
