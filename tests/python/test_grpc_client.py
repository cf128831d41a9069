"""Smoke test of examples/python/client.py and the sea_client library it runs on (the wheel
built by the `sea_client_pkg` fixture) against the real sea-serve binary, which also checks
graceful shutdown: SIGTERM while a stream is provably open (its request side is held
half-sent until the server has stopped being ready), every frame answered in order, exit
status 0."""

import concurrent.futures
import importlib
import signal
import sys
import threading

import pytest
from conftest import REPO, TIMEOUT, metric, status, wait_for


def test_example_cli(sea_server, sea_client_pkg, capsys):
    sys.path.insert(0, str(REPO / "examples" / "python"))
    try:
        example = importlib.import_module("client")
    finally:
        sys.path.remove(str(REPO / "examples" / "python"))
    golden = REPO / "models" / "sea-tiny" / "golden"
    example.main(["--addr", sea_server.grpc, "--top-k", "2", str(golden / "case0.jpg"), str(golden / "case1.jpg")])
    example.main(["--addr", sea_server.grpc, "--stream", str(golden / "case0.jpg"), str(golden / "case1.jpg")])
    example.main(["--addr", sea_server.grpc, "--action", "pour", "--text", "I will hold the bottle",
                  str(golden / "case0.jpg")])
    out = capsys.readouterr().out
    assert out.count("case0.jpg (320x240)") == 3 and out.count("case1.jpg (240x320)") == 2, out
    assert "  1. I will " in out and "nearest captions:\n    I will hold the bottle  " in out, out


def test_unary_stream_and_graceful_shutdown(sea_server, sea_client_pkg):
    sea = sea_client_pkg
    http = sea_server.http
    c = sea.Client(sea_server.grpc, timeout=TIMEOUT)
    img = (REPO / "models" / "sea-tiny" / "golden" / "case0.jpg").read_bytes()
    r = c.predict(img, top_k=3)
    assert len(r.intentions) == 3 and r.intentions[0].caption.startswith("I will ")
    assert c.model().name == "sea-tiny"
    with pytest.raises(sea.SeaError) as e:
        c.predict(b"not an image")
    assert e.value.status == "INVALID_ARGUMENT"
    # An intent query: where would I pour, and where is "the bottle I would hold"?
    r = c.predict(img, top_k=5, action="pour", text="I will hold the bottle")
    assert {p.action for p in r.intentions} == {"pour"}
    assert r.query.nearest[0].caption == "I will hold the bottle"
    assert r.query.nearest[0].similarity >= 0.999
    with pytest.raises(sea.SeaError) as e:
        c.predict(img, action="fly")
    assert e.value.status == "INVALID_ARGUMENT" and "unknown action" in e.value.message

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
        stream = pool.submit(lambda: list(c.stream(frames(), top_k=1, timeout=TIMEOUT)))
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
    codes = ["ok" if r.ok else r.error.code for r in out]
    assert set(codes[:20]) == {"ok"}, codes
    assert set(codes[20:]) == {"not_ready"}, codes
