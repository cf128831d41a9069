"""Shared by tests/python and models/tests (stdlib and pytest only): a `sea-serve serve` child
on ports it binds itself, and the pytest hooks both conftests install."""

import collections
import json
import os
import re
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BUNDLE = REPO / "models" / "sea-tiny"
_servers: list["Server"] = []  # every server running, or stopped during the current test


# What `cargo test --workspace` builds, plus the sea-bench binary: the same feature set, so
# after the Rust tests nothing is compiled again (a narrower `cargo build` unifies features
# differently and rebuilds most dependencies). `make test-dist` builds with the same targets.
CARGO_BUILD = ["cargo", "build", "--workspace", "--bins", "--tests"]


def build_binaries() -> Path:
    """Builds (or confirms current) the debug binaries; returns their folder."""
    subprocess.run(CARGO_BUILD, cwd=REPO, check=True)
    return REPO / "target" / "debug"


@pytest.fixture(scope="session")
def sea_serve_binary() -> Path:
    """The debug sea-serve binary."""
    return build_binaries() / "sea-serve"


class Server:
    """`sea-serve serve` on 127.0.0.1 port 0 (HTTP and gRPC): `http`, `grpc` (and `admin`
    with --admin-addr) are the "host:port" it reports in its JSON log. A thread keeps the last
    lines of its output (the pipe never fills); they go into the report of a failing test.
    The constructor returns once /readyz answers 200 (`ready=False`: once it answers at all)."""

    def __init__(self, binary: Path, *extra: str, bundle: Path | None = BUNDLE, timeout: float = 120,
                 ready: bool = True):
        model = ["--model", str(bundle)] if bundle else []
        self.proc = subprocess.Popen(
            [str(binary), "serve", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0",
             "--log-format", "json", *model, *extra],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, errors="replace",
            # ONNX Runtime's threads must not busy-wait beside the test and its browser.
            env=dict(os.environ, SEA_ORT_SPINNING="false"))
        self.http = self.grpc = self.admin = None
        self.lines = collections.deque(maxlen=400)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        _servers.append(self)
        self._wait_ready(timeout, 200 if ready else None)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            if self.http is None:
                fields = _json(line).get("fields", {})
                if "http_addr" in fields and "grpc_addr" in fields:
                    admin = re.search(r"[\d.]+:\d+", str(fields.get("admin")))  # "Some(host:port)"
                    self.admin = admin and admin.group()
                    self.grpc, self.http = fields["grpc_addr"], fields["http_addr"]

    def _wait_ready(self, timeout: float, want: int | None) -> None:
        """Until /readyz answers `want` (None: anything); fails at once, with the log, when the
        process exits."""
        deadline = time.monotonic() + timeout

        def answered() -> bool:
            got = self.http and status(f"http://{self.http}/readyz", timeout=2)
            return bool(got) and (want is None or got == want)

        while not answered():
            if self.proc.poll() is not None:
                self.fail(f"exited with status {self.proc.returncode} before it was ready")
            if time.monotonic() > deadline:
                self.fail(f"not ready after {timeout} s")
            time.sleep(0.05)

    def log(self) -> str:
        return "".join(self.lines)

    def fail(self, why: str) -> None:
        self.stop()
        _servers.remove(self)  # its log is in the message
        pytest.fail(f"sea-serve {why}; its log:\n{self.log()}", pytrace=False)

    def stop(self) -> None:
        """Kills it (if still running) and waits for it and its log."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self._reader.join(timeout=10)

    def __enter__(self) -> "Server":
        return self

    def __exit__(self, *_) -> None:
        self.stop()


def _json(line: str) -> dict:
    try:
        v = json.loads(line)
    except ValueError:
        return {}
    return v if isinstance(v, dict) else {}


def status(url: str, timeout: float = 10) -> int | None:
    """The HTTP status of GET `url`; None when nothing answered."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code
    except OSError:
        return None


def ci() -> bool:
    return os.environ.get("CI", "").lower() not in ("", "0", "false")


def pytest_runtest_logstart(nodeid, location):
    _servers[:] = [s for s in _servers if s.proc.poll() is None]


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    """With CI set a skip fails (it would hide a missing tool or file); a failing test's
    report carries the log of every server that ran during it."""
    report = yield
    if report.skipped and ci() and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        report.longrepr = f"skipped with CI set, which fails (CI must have what every test needs): {reason}"
    if report.failed:
        for s in _servers:
            state = "running" if s.proc.poll() is None else f"exit status {s.proc.returncode}"
            report.sections.append((f"sea-serve log (HTTP {s.http}, {state})", s.log()))
    return report
