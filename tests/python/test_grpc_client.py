"""Smoke test of examples/python/client.py (grpcio) against the real sea-serve binary, which
also checks graceful shutdown: SIGTERM while a stream is provably open (its request side is
held half-sent until the server has stopped being ready), every frame answered in order,
exit status 0."""

import signal
import sys
import threading
import time
import urllib.request
from pathlib import Path

import grpc
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "examples" / "python"))
import client as sea_client  # noqa: E402


@pytest.fixture(scope="module")
def server(sea_server):
    return sea_server


def _ready(http: str) -> bool:
    try:
        return urllib.request.urlopen(f"http://{http}/readyz", timeout=1).status == 200
    except OSError:  # 503 while draining, or refused once the listener closed
        return False


def test_unary_stream_and_graceful_shutdown(server):
    proc, http, addr = server
    c = sea_client.Client(addr)
    img = (REPO / "models" / "sea-tiny" / "golden" / "case0.jpg").read_bytes()
    r = c.predict(img, top_k=3)
    assert len(r.predictions) == 3 and r.predictions[0].caption.startswith("I will ")
    assert c.model().name == "sea-tiny"
    with pytest.raises(grpc.RpcError) as e:
        c.predict(b"not an image")
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    # An intent query: where would I pour, and where is "the bottle I would hold"?
    r = c.predict(img, top_k=5, action="pour", text="I will hold the bottle")
    assert {p.action for p in r.predictions} == {"pour"}
    assert r.query.nearest[0].caption == "I will hold the bottle"
    assert r.query.nearest[0].similarity >= 0.999
    with pytest.raises(grpc.RpcError) as e:
        c.predict(img, action="fly")
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "unknown action" in e.value.details()

    half_sent, draining = threading.Event(), threading.Event()

    def frames():
        for _ in range(20):
            yield img
        half_sent.set()
        assert draining.wait(timeout=30), "the test never signalled"
        for _ in range(20):
            yield img

    results = {}
    t = threading.Thread(target=lambda: results.update(out=c.stream(frames(), top_k=1)))
    t.start()
    assert half_sent.wait(timeout=30)
    time.sleep(0.5)  # the first half is computed; the stream stays open
    proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 10
    while _ready(http) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not _ready(http), "SIGTERM must turn readiness off"
    draining.set()
    t.join(timeout=60)
    assert proc.wait(timeout=60) == 0
    out = results["out"]
    assert [r.frame_id for r in out] == list(range(40)), "every frame answered, in order"
    # Frames sent before SIGTERM were answered; frames sent into the open stream after the
    # drain began are refused, on the same stream.
    codes = ["ok" if not r.HasField("error") else r.error.code for r in out]
    assert set(codes[:20]) == {"ok"}, codes
    assert set(codes[20:]) == {"not_ready"}, codes
