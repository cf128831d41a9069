import shutil
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / "sea-tiny"
REPO = ROOT.parent


@pytest.fixture(scope="session")
def small_data(tmp_path_factory) -> Path:
    """A small synthetic dataset (3 train, 2 exo, 2 test images per pair)."""
    from sea import synth

    out = tmp_path_factory.mktemp("synth")
    synth.generate(out, seed=0, train_per_pair=3, exo_per_pair=2, test_per_pair=2)
    return out


@pytest.fixture()
def bundle_copy(tmp_path) -> Path:
    dst = tmp_path / "bundle"
    shutil.copytree(BUNDLE, dst)
    return dst


@pytest.fixture(scope="session")
def sea_serve_binary() -> Path:
    """The debug sea-serve binary, built (or confirmed current) by cargo first."""
    subprocess.run(["cargo", "build", "--bin", "sea-serve"], cwd=REPO, check=True)
    return REPO / "target" / "debug" / "sea-serve"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def sea_server(sea_serve_binary):
    """A real `sea-serve serve` on free loopback ports with models/sea-tiny, ready:
    yields (process, HTTP address, gRPC address); killed at the end if still running."""
    http, grpc_port = _port(), _port()
    proc = subprocess.Popen([str(sea_serve_binary), "serve", "--http-addr", f"127.0.0.1:{http}",
                             "--grpc-addr", f"127.0.0.1:{grpc_port}", "--model", str(BUNDLE)], cwd=REPO)
    for _ in range(300):
        try:
            if urllib.request.urlopen(f"http://127.0.0.1:{http}/readyz", timeout=1).status == 200:
                break
        except OSError:
            time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("sea-serve did not become ready")
    yield proc, f"127.0.0.1:{http}", f"127.0.0.1:{grpc_port}"
    if proc.poll() is None:
        proc.kill()
        proc.wait()
