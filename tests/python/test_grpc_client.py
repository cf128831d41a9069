"""Smoke test of examples/python/client.py (grpcio) against the real sea-serve binary, which
also checks graceful shutdown: SIGTERM while a stream is provably open (its request side is
held half-sent until the server has stopped being ready), every frame answered in order,
exit status 0."""

import concurrent.futures
import signal
import sys
import threading

import grpc
import pytest
from conftest import REPO, TIMEOUT, metric, status, wait_for, with_deadline

sys.path.insert(0, str(REPO / "examples" / "python"))
import client as sea_client  # noqa: E402


def test_unary_stream_and_graceful_shutdown(sea_server):
    http = sea_server.http
    c = sea_client.Client(sea_server.grpc)
    c.stub = c.rpc.AffordanceStub(with_deadline(c.channel))  # the example's stream sets no deadline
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

    draining = threading.Event()

    def frames():
        for _ in range(20):
            yield img
        assert draining.wait(timeout=TIMEOUT), "the test never signalled"
        for _ in range(20):
            yield img

    answered = 'sea_stream_frames_total{status="OK"}'
    before = metric(http, answered)
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        stream = pool.submit(c.stream, frames(), top_k=1)
        # The first half is computed; the stream stays open, its request side held.
        wait_for(lambda: metric(http, answered) >= before + 20 or stream.done(), "the first 20 frames answered")
        sea_server.proc.send_signal(signal.SIGTERM)
        wait_for(lambda: status(f"http://{http}/readyz", timeout=2) != 200, "SIGTERM turning readiness off")
        draining.set()
        out = stream.result(timeout=TIMEOUT)
    assert sea_server.proc.wait(timeout=TIMEOUT) == 0
    assert [r.frame_id for r in out] == list(range(40)), "every frame answered, in order"
    # Frames sent before SIGTERM were answered; frames sent into the open stream after the
    # drain began are refused, on the same stream.
    codes = ["ok" if not r.HasField("error") else r.error.code for r in out]
    assert set(codes[:20]) == {"ok"}, codes
    assert set(codes[20:]) == {"not_ready"}, codes
