"""Fixtures of the server's Python tests: the sea-serve binary and a real server on free
loopback ports (run with the small test venv: scripts/setup-test-venv.sh)."""

import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BUNDLE = REPO / "models" / "sea-tiny"


@pytest.fixture(scope="session")
def sea_serve_binary() -> Path:
    """The debug sea-serve binary, built (or confirmed current) by cargo first."""
    subprocess.run(["cargo", "build", "--bin", "sea-serve"], cwd=REPO, check=True)
    return REPO / "target" / "debug" / "sea-serve"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(binary: Path, *extra: str, bundle: Path = BUNDLE):
    """Starts `sea-serve serve` with `bundle` (models/sea-tiny) on free loopback ports plus
    `extra` flags and waits until it is ready: (process, HTTP address, gRPC address)."""
    http, grpc_port = _port(), _port()
    proc = subprocess.Popen([str(binary), "serve", "--http-addr", f"127.0.0.1:{http}",
                             "--grpc-addr", f"127.0.0.1:{grpc_port}", "--model", str(bundle), *extra], cwd=REPO)
    for _ in range(300):
        try:
            if urllib.request.urlopen(f"http://127.0.0.1:{http}/readyz", timeout=1).status == 200:
                break
        except OSError:
            time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("sea-serve did not become ready")
    return proc, f"127.0.0.1:{http}", f"127.0.0.1:{grpc_port}"


def stop_server(proc) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def sea_server(sea_serve_binary):
    """A real `sea-serve serve` on free loopback ports with models/sea-tiny, ready:
    yields (process, HTTP address, gRPC address); killed at the end if still running."""
    server = start_server(sea_serve_binary)
    yield server
    stop_server(server[0])
