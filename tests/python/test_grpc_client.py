"""Smoke test of examples/python/client.py (grpcio) against the real sea-serve binary, which
also checks graceful shutdown: SIGTERM mid-stream, every frame answered, exit status 0."""

import signal
import sys
import threading
import time
from pathlib import Path

import grpc
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "examples" / "python"))
import client as sea_client  # noqa: E402


@pytest.fixture(scope="module")
def server(sea_server):
    proc, _, grpc_addr = sea_server
    return proc, grpc_addr


def test_unary_stream_and_graceful_shutdown(server):
    proc, addr = server
    c = sea_client.Client(addr)
    img = (REPO / "models" / "sea-tiny" / "golden" / "case0.jpg").read_bytes()
    r = c.predict(img, top_k=3)
    assert len(r.predictions) == 3 and r.predictions[0].caption.startswith("I will ")
    assert c.model().name == "sea-tiny"
    with pytest.raises(grpc.RpcError) as e:
        c.predict(b"not an image")
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT

    frames = [img] * 40
    results = {}
    t = threading.Thread(target=lambda: results.update(out=c.stream(frames, top_k=1)))
    t.start()
    time.sleep(0.3)  # the stream is in flight
    proc.send_signal(signal.SIGTERM)
    t.join(timeout=60)
    assert proc.wait(timeout=60) == 0
    out = results["out"]
    assert [r.frame_id for r in out] == list(range(40)), "every frame answered, in order"
    # Frames already computing finish; frames read after the drain began are refused.
    codes = ["ok" if not r.HasField("error") else r.error.code for r in out]
    assert codes[0] == "ok" and set(codes) <= {"ok", "not_ready"}, codes
    assert codes == sorted(codes, key=lambda c: c != "ok"), codes
