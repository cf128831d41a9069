"""The Python client library (clients/python, `sea_client`), built into a wheel from a clean
copy of the tree (`sea_client_pkg`), against the real sea-serve binary (with an API key) and,
for what a real server does not do on demand (another API version, UNAVAILABLE with
retry-after), against tiny in-process grpcio servers of the same proto."""

import asyncio
import concurrent.futures
import importlib
import io
import json
import subprocess
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import grpc
import numpy as np
import pytest
from conftest import REPO, TIMEOUT
from PIL import Image
from support import Server

KEY = "s3cret-key"
GOLDEN = REPO / "models" / "sea-tiny" / "golden"
JPEG = GOLDEN / "case0.jpg"


@pytest.fixture(scope="module")
def server(sea_serve_binary):
    """sea-serve with models/sea-tiny and an API key."""
    with Server(sea_serve_binary, "--api-key", KEY) as s:
        yield s


@pytest.fixture(scope="module")
def sea(sea_client_pkg):
    return sea_client_pkg


@pytest.fixture(scope="module")
def client(sea, server):
    with sea.Client(server.grpc, api_key=KEY, timeout=TIMEOUT) as c:
        yield c


def rgb() -> np.ndarray:
    with Image.open(JPEG) as im:
        return np.asarray(im.convert("RGB"))


def png(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


def summary(answer):
    return [(i.caption, round(i.score, 6)) for i in answer.intentions]


def test_wheel_is_built_and_checks_the_server(sea, client):
    assert sea.__file__.endswith("site/sea_client/__init__.py")
    assert (client.server_info.name, client.server_info.api_versions) == ("sea-serve", ["sea.v1"])
    assert client.server() == client.server_info
    info = client.model()
    assert info.name == "sea-tiny" and info.pairs and info.input_width > 0 and info.text_queries
    assert [(m.name, m.state, m.default) for m in client.models()] == [("sea-tiny", "READY", True)]


def test_predict_takes_every_kind_of_image(sea, client):
    from_bytes = client.predict(JPEG.read_bytes(), top_k=3)
    assert len(from_bytes.intentions) == 3
    top = from_bytes.intentions[0]
    assert top.caption.startswith("I will ") and top.rank == 1 and top.heatmap is not None
    assert repr(top).startswith(f"Intention(1: {top.caption!r}, score=")
    assert (from_bytes.width, from_bytes.height, from_bytes.model_name) == (320, 240, "sea-tiny")
    assert set(from_bytes.timing) == {"queue", "preprocess", "inference", "postprocess"}
    assert summary(client.predict(str(JPEG), top_k=3)) == summary(from_bytes)
    assert summary(client.predict(JPEG, top_k=3)) == summary(from_bytes)

    pixels = rgb()
    frame = client.predict(pixels, top_k=3)
    # OpenCV's BGR (a reversed view: not contiguous, repacked) gives the same answer.
    bgr = client.predict(pixels[..., ::-1], pixel_format="bgr8", top_k=3)
    assert summary(bgr) == summary(frame)
    assert np.array_equal(bgr.intentions[0].heatmap.values, frame.intentions[0].heatmap.values)
    with Image.open(JPEG) as im:
        assert summary(client.predict(im.convert("RGB"), top_k=3)) == summary(frame)
        assert summary(client.predict(im.convert("RGBA"), top_k=3)) == summary(frame)
    # The same pixels PNG-encoded: the same top caption, the heatmap within one level.
    encoded = client.predict(png(pixels), top_k=3)
    assert encoded.intentions[0].caption == frame.intentions[0].caption
    diff = np.abs(encoded.intentions[0].heatmap.values - frame.intentions[0].heatmap.values)
    assert diff.max() <= 1 / 255 + 1e-6
    # A crop of a bigger frame: rows sent with their stride, the same as the packed crop.
    big = np.zeros((300, 400, 3), np.uint8)
    big[20:260, 30:350] = pixels
    view = big[20:260, 30:350]
    assert sea._convert.image_input(view).row_stride == 400 * 3
    assert summary(client.predict(view, top_k=3)) == summary(frame)
    # Grayscale (HxW is mono8) and an explicit RawImage.
    gray = np.asarray(Image.fromarray(pixels).convert("L"))
    mono = client.predict(gray, top_k=2)
    assert summary(mono) == summary(client.predict(sea.RawImage(gray.tobytes(), 320, 240, "mono8"), top_k=2))
    with pytest.raises(TypeError):
        client.predict(pixels.astype(np.float32))
    with pytest.raises(ValueError):
        client.predict(pixels, pixel_format="rgba8")


def test_intents(client):
    img = JPEG.read_bytes()
    pour = client.predict(img, top_k=5, action="pour")
    assert pour.intentions and {i.action for i in pour.intentions} == {"pour"}
    text = client.predict(img, text="I will hold the bottle", heatmap="u8")
    assert text.query is not None and text.query.text == "I will hold the bottle"
    assert text.query.nearest[0].caption == "I will hold the bottle" and text.query.nearest[0].similarity >= 0.999
    assert text.query.heatmap.values.shape == (240, 320)
    heads = client.predict(img, ranking="heads", top_k=1)
    assert heads.intentions[0].caption.startswith("I will ")


def test_heatmap_encodings(client):
    img = JPEG.read_bytes()
    maps = {enc: client.predict(img, top_k=1, heatmap=enc).intentions[0].heatmap for enc in ("png", "u8", "raw")}
    for enc, h in maps.items():
        v = h.values
        assert h.encoding == enc and v.shape == (240, 320) and v.dtype == np.float32, enc
        assert 0 <= v.min() and v.max() <= 1 and v.max() > 0, enc
        assert h.image().mode == "L" and h.image().size == (320, 240)
        assert v[h.peak[1], h.peak[0]] == v.max()
    assert np.array_equal(maps["png"].values, maps["u8"].values)
    assert np.abs(maps["png"].values - maps["raw"].values).max() <= 0.5 / 255 + 1e-6
    assert client.predict(img, heatmap="none").intentions[0].heatmap is None
    all_maps = client.predict(img, top_k=3, heatmaps="all", heatmap_size="grid")
    grid = all_maps.intentions[2].heatmap
    assert grid.width < 320 and grid.scale_x == pytest.approx(320 / grid.width)
    x, y = grid.to_image_coords(0, 0)
    assert x == pytest.approx(grid.scale_x / 2 - 0.5) and y == pytest.approx(grid.scale_y / 2 - 0.5)


def test_stream_in_order(sea, client):
    pixels, img = rgb(), JPEG.read_bytes()
    now = time.time()
    frames = [img, pixels, sea.Frame(JPEG, frame_id=100, capture_time=now), b"not an image",
              sea.Frame(pixels, options={"action": "pour"}), pixels[..., ::-1].copy()]
    out = list(client.stream(frames, top_k=2, timeout=TIMEOUT))
    assert [a.frame_id for a in out] == [0, 1, 100, 3, 4, 5]
    assert [a.ok for a in out] == [True, True, True, False, True, True]
    assert out[3].answer is None and out[3].error.code == "undecodable_image"
    assert out[3].error.status == "INVALID_ARGUMENT"
    assert abs(out[2].answer.capture_time_us - int(now * 1e6)) <= 1
    assert out[2].answer.received_time_us > 0 and out[2].answer.reply_time_us >= out[2].answer.received_time_us
    assert {i.action for i in out[4].answer.intentions} == {"pour"}
    assert summary(out[0].answer) == summary(out[2].answer)
    # An old capture time with max_age_ms: answered stale, not computed.
    (old,) = client.stream([sea.Frame(img, capture_time=now - 60)], max_age_ms=1000, timeout=TIMEOUT)
    assert old.stale and not old.ok and old.error.code == "stale"


@pytest.fixture(scope="module")
def slow_batcher(sea_serve_binary):
    """A server whose batcher holds a frame 1.5 s for company: frames sent together queue."""
    with Server(sea_serve_binary, "--max-batch-size", "8", "--max-queue-delay-us", "1500000",
                "--stream-max-inflight", "4") as s:
        yield s


def test_stream_latest_only(sea, slow_batcher):
    with sea.Client(slow_batcher.grpc, timeout=TIMEOUT) as c:
        img = JPEG.read_bytes()
        out = list(c.stream([img] * 3, latest_only=True, top_k=1, timeout=TIMEOUT))
        assert [a.frame_id for a in out] == [0, 1, 2]
        # The third frame replaced the two still queued; the last frame is never superseded.
        assert [a.superseded for a in out] == [True, True, False], [a.error for a in out]
        assert out[0].error.code == "superseded" and out[0].error.status == "ABORTED"
        assert out[2].ok and len(out[2].answer.intentions) == 1
        # Without latest_only every frame is computed.
        assert all(a.ok for a in c.stream([img] * 3, top_k=1, timeout=TIMEOUT))


def test_stream_frame_source_error_is_raised(client):
    def frames():
        yield JPEG.read_bytes()
        raise RuntimeError("camera unplugged")

    answers = []
    with pytest.raises(RuntimeError, match="camera unplugged"):
        for a in client.stream(frames(), timeout=TIMEOUT):
            answers.append(a)
    assert [a.ok for a in answers] == [True]


def test_errors(sea, server, client):
    with pytest.raises(sea.SeaError) as e:
        client.predict(JPEG.read_bytes(), action="fly")
    assert e.value.code == "unknown_label" and e.value.status == "INVALID_ARGUMENT" and "fly" in e.value.message
    with pytest.raises(sea.SeaError) as e:
        client.predict(b"not an image")
    assert e.value.code == "undecodable_image"
    # Priority levels: the server has two; a third is refused, the second answers.
    assert client.predict(JPEG, priority=2, top_k=1).intentions
    with pytest.raises(sea.SeaError) as e:
        client.predict(JPEG, priority=3)
    assert (e.value.code, e.value.status) == ("invalid_options", "INVALID_ARGUMENT") and "priority 3" in e.value.message
    for key in ("wrong", None):
        with pytest.raises(sea.SeaError) as e:
            sea.Client(server.grpc, api_key=key, timeout=TIMEOUT)
        assert e.value.code == "unauthorized" and e.value.status == "UNAUTHENTICATED"


def test_async_client(sea, server):
    async def main():
        async with sea.AsyncClient(server.grpc, api_key=KEY, timeout=TIMEOUT) as c:
            assert c.server_info.api_versions == ["sea.v1"]
            one = await c.predict(JPEG.read_bytes(), top_k=3)
            assert (await c.model()).name == "sea-tiny"

            async def frames():
                for i in range(4):
                    yield sea.Frame(JPEG, frame_id=10 + i)
                    await asyncio.sleep(0)

            streamed = [a async for a in c.stream(frames(), top_k=3, timeout=TIMEOUT)]
            from_list = [a async for a in c.stream([rgb(), b"junk"], top_k=3, timeout=TIMEOUT)]
            with pytest.raises(sea.SeaError) as e:
                await c.predict(JPEG.read_bytes(), action="fly")
            assert e.value.code == "unknown_label"
        return one, streamed, from_list

    one, streamed, from_list = asyncio.run(asyncio.wait_for(main(), TIMEOUT))
    assert [a.frame_id for a in streamed] == [10, 11, 12, 13] and all(a.ok for a in streamed)
    assert summary(streamed[0].answer) == summary(one)
    assert from_list[0].ok and from_list[1].error.code == "undecodable_image"


def test_http_client(sea, server, client):
    with sea.HttpClient(f"http://{server.http}", api_key=KEY, timeout=TIMEOUT) as h:
        assert h.server_info.api_versions == ["sea.v1"] and h.server_info.name == "sea-serve"
        over_http = h.predict(JPEG, top_k=3)
        over_grpc = client.predict(JPEG, top_k=3)
        assert over_http.intentions[0].caption == over_grpc.intentions[0].caption
        assert [i.score for i in over_http.intentions] == pytest.approx([i.score for i in over_grpc.intentions])
        assert np.array_equal(over_http.intentions[0].heatmap.values, over_grpc.intentions[0].heatmap.values)
        # A raw frame (octet-stream with its layout) and an intent.
        raw = h.predict(rgb()[..., ::-1], pixel_format="bgr8", top_k=3, heatmap="raw", heatmap_size="grid")
        assert summary(raw) == summary(client.predict(rgb(), top_k=3))
        assert raw.intentions[0].heatmap.encoding == "raw" and raw.intentions[0].heatmap.values.dtype == np.float32
        assert {i.action for i in h.predict(JPEG, action="pour").intentions} == {"pour"}
        assert h.model().name == "sea-tiny" and h.model("sea-tiny").pairs == client.model().pairs
        with pytest.raises(sea.SeaError) as e:
            h.predict(b"not an image")
        assert (e.value.code, e.value.status) == ("undecodable_image", 400)
        assert h.predict(JPEG, priority=2, top_k=1).intentions
        with pytest.raises(sea.SeaError) as e:
            h.predict(JPEG, priority=3)
        assert (e.value.code, e.value.status) == ("invalid_options", 422)
    with pytest.raises(sea.SeaError) as e:
        sea.HttpClient(f"http://{server.http}", api_key="wrong", timeout=TIMEOUT)
    assert (e.value.code, e.value.status) == ("unauthorized", 401)


# --- in-process fakes ---------------------------------------------------------------------


class Fake:
    """A grpcio server of sea.v1.Affordance whose handlers the test supplies."""

    def __init__(self, sea, credentials=None, **handlers):
        pb2_grpc = importlib.import_module("sea_client._pb.affordance_pb2_grpc")
        servicer = type("FakeAffordance", (pb2_grpc.AffordanceServicer,), {
            name: (lambda f: lambda _self, request, context: f(request, context))(f) for name, f in handlers.items()})()
        self.server = grpc.server(concurrent.futures.ThreadPoolExecutor(4))
        pb2_grpc.add_AffordanceServicer_to_server(servicer, self.server)
        if credentials is None:
            self.target = f"127.0.0.1:{self.server.add_insecure_port('127.0.0.1:0')}"
        else:
            self.target = f"localhost:{self.server.add_secure_port('127.0.0.1:0', credentials)}"
        self.server.start()

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.server.stop(grace=None).wait(TIMEOUT)


def server_info(pb, versions=("sea.v1",)):
    return lambda request, context: pb.ServerInfo(name="fake", version="9.9.9", api_versions=list(versions))


def test_incompatible_server(sea):
    pb = importlib.import_module("sea_client._pb.affordance_pb2")
    with Fake(sea, GetServer=server_info(pb, ["sea.v9"])) as fake:
        with pytest.raises(sea.IncompatibleServer) as e:
            sea.Client(fake.target, timeout=TIMEOUT)
        assert isinstance(e.value, sea.SeaError) and e.value.code == "incompatible"
        assert "fake 9.9.9" in e.value.message and "sea.v9" in e.value.message and "sea.v1" in e.value.message

        async def connect():
            async with sea.AsyncClient(fake.target, timeout=TIMEOUT):
                pass

        with pytest.raises(sea.IncompatibleServer):
            asyncio.run(asyncio.wait_for(connect(), TIMEOUT))
    # A server without GetServer at all.
    with Fake(sea) as fake, pytest.raises(sea.IncompatibleServer):
        sea.Client(fake.target, timeout=TIMEOUT)

    class Old(BaseHTTPRequestHandler):
        def do_GET(self):
            body = json.dumps({"name": "fake", "version": "9.9.9", "api_versions": ["sea.v9"]}).encode()
            self.send_response(200)
            self.send_header("content-type", "application/json")
            self.send_header("content-length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *_):
            pass

    http = ThreadingHTTPServer(("127.0.0.1", 0), Old)
    threading.Thread(target=http.serve_forever, daemon=True).start()
    try:
        with pytest.raises(sea.IncompatibleServer):
            sea.HttpClient(f"http://127.0.0.1:{http.server_address[1]}", timeout=TIMEOUT)
    finally:
        http.shutdown()
        http.server_close()


def overloaded(context, retry_after):
    context.set_trailing_metadata((("sea-error-code", "overloaded"), ("retry-after", retry_after)))
    context.abort(grpc.StatusCode.UNAVAILABLE, "the queue is full")


def test_retry_honours_retry_after(sea):
    pb = importlib.import_module("sea_client._pb.affordance_pb2")
    calls = []

    def predict(request, context):
        calls.append(time.monotonic())
        if len(calls) == 1:
            overloaded(context, "0.2")
        return pb.PredictResponse(model_name="fake", width=2, height=1, predictions=[
            pb.Intention(rank=1, action="cut_with", object="knife", caption="I will cut with the knife", score=0.9,
                         known_pair=True)])

    with Fake(sea, GetServer=server_info(pb), Predict=predict) as fake, \
            sea.Client(fake.target, timeout=TIMEOUT) as c:
        start = time.monotonic()
        answer = c.predict(b"img")
        elapsed = time.monotonic() - start
        assert len(calls) == 2, "one retry"
        assert calls[1] - calls[0] >= 0.2 and elapsed >= 0.2
        assert answer.intentions[0].caption == "I will cut with the knife" and answer.model_name == "fake"

        calls.clear()

        async def again():
            async with sea.AsyncClient(fake.target, timeout=TIMEOUT) as ac:
                return await ac.predict(b"img")

        assert asyncio.run(asyncio.wait_for(again(), TIMEOUT)).intentions[0].known_pair
        assert len(calls) == 2 and calls[1] - calls[0] >= 0.2


def test_retries_never_pass_the_deadline(sea):
    pb = importlib.import_module("sea_client._pb.affordance_pb2")
    calls = []
    release = threading.Event()

    def predict(request, context):
        calls.append(time.monotonic())
        if request.top_k == 7:  # a slow answer: past the call's deadline
            release.wait(TIMEOUT)
            return pb.PredictResponse()
        overloaded(context, "5")

    with Fake(sea, GetServer=server_info(pb), Predict=predict) as fake, \
            sea.Client(fake.target, timeout=TIMEOUT) as c:
        with pytest.raises(sea.SeaError) as e:
            c.predict(b"img", timeout=0.5)
        # Waiting 5 s would pass the 0.5 s deadline: the overload is reported, not retried.
        assert len(calls) == 1
        assert (e.value.code, e.value.status, e.value.retry_after) == ("overloaded", "UNAVAILABLE", 5.0)
        # The handler holds its answer until after the call returns: only the deadline ends it.
        with pytest.raises(sea.SeaError) as e:
            c.predict(b"img", top_k=7, timeout=0.3)
        release.set()
        assert (e.value.code, e.value.status) == ("deadline_exceeded", "DEADLINE_EXCEEDED")


def test_readme_three_lines(sea, sea_server):
    """The README's three lines, as written, give a heatmap as a numpy array."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("## Client libraries", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    assert len(code.strip().splitlines()) == 3, code
    code = code.replace("127.0.0.1:50051", sea_server.grpc).replace(
        '"models/sea-tiny/golden/case0.jpg"', repr(str(JPEG)))
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    heatmap = scope["heatmap"]
    assert isinstance(heatmap, np.ndarray) and heatmap.dtype == np.float32 and heatmap.shape == (240, 320)


def test_statuses_without_a_server_code():
    """What the transport, a proxy or the client's deadline answers: the Rust client's codes;
    a retry-after that is not a finite, non-negative number is ignored."""
    from sea_client._errors import from_grpc

    S = grpc.StatusCode
    got = {s: from_grpc(s, "x", ()).code for s in (S.UNAVAILABLE, S.CANCELLED, S.DEADLINE_EXCEEDED,
                                                   S.UNAUTHENTICATED, S.UNIMPLEMENTED, S.INTERNAL)}
    assert got == {S.UNAVAILABLE: "transport", S.CANCELLED: "transport", S.DEADLINE_EXCEEDED: "deadline_exceeded",
                   S.UNAUTHENTICATED: "unauthorized", S.UNIMPLEMENTED: "unimplemented", S.INTERNAL: "transport"}
    for wait in ("inf", "nan", "-1", "soon"):
        assert from_grpc(S.UNAVAILABLE, "x", [("retry-after", wait)]).retry_after is None, wait
    assert from_grpc(S.UNAVAILABLE, "x", [("sea-error-code", "overloaded"), ("retry-after", "2")]).retry_after == 2.0


def ca_and_leaves(folder):
    """A CA (openssl) and the certificates it signed for the server (localhost) and a
    client: {"ca": pem, "server": (cert, key), "client": (cert, key)}, PEM bytes."""
    def openssl(*args):
        done = subprocess.run(["openssl", *args], cwd=folder, capture_output=True, text=True, timeout=TIMEOUT)
        assert done.returncode == 0, f"openssl {' '.join(args)}:\n{done.stderr}"

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-subj", "/CN=test-ca", "-days", "1",
            "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign")
    for name, host in (("server", "localhost"), ("client", "robot-7")):
        (folder / f"{name}.ext").write_text(f"subjectAltName=DNS:{host}\n")
        openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={host}")
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                "-out", f"{name}.pem", "-days", "1", "-extfile", f"{name}.ext")
    read = lambda f: (folder / f).read_bytes()  # noqa: E731
    return {"ca": read("ca.pem"), "server": (read("server.pem"), read("server.key")),
            "client": (read("client.pem"), read("client.key"))}


def test_client_certificates(sea, tmp_path):
    """mTLS: the client certificate reaches a server that requires one from its CA (PEM bytes
    or file paths); without it the call fails as a SeaError. sea-serve's own listener asks for
    no client certificate yet, so the server is an in-process grpcio one."""
    pb = importlib.import_module("sea_client._pb.affordance_pb2")
    pki = ca_and_leaves(tmp_path)
    peers = []

    def get_server(request, context):
        peers.append(context.auth_context().get("x509_subject_alternative_name"))
        return pb.ServerInfo(name="fake", version="9.9.9", api_versions=["sea.v1"])

    creds = grpc.ssl_server_credentials([pki["server"][::-1]], root_certificates=pki["ca"], require_client_auth=True)
    with Fake(sea, credentials=creds, GetServer=get_server) as fake:
        cert, key = pki["client"]
        with sea.Client(fake.target, root_certificates=pki["ca"], certificate_chain=cert, private_key=key,
                        timeout=TIMEOUT) as c:
            assert c.server_info.name == "fake"
        with sea.Client(fake.target, root_certificates=tmp_path / "ca.pem", certificate_chain=tmp_path / "client.pem",
                        private_key=tmp_path / "client.key", timeout=TIMEOUT):
            pass
        assert peers == [[b"robot-7"], [b"robot-7"]], peers

        async def connect():
            async with sea.AsyncClient(fake.target, root_certificates=pki["ca"], certificate_chain=cert,
                                       private_key=key, timeout=TIMEOUT) as ac:
                return ac.server_info.name

        assert asyncio.run(asyncio.wait_for(connect(), TIMEOUT)) == "fake"
        with pytest.raises(sea.SeaError) as e:
            sea.Client(fake.target, root_certificates=pki["ca"], timeout=TIMEOUT, retries=0)
        assert e.value.status == "UNAVAILABLE", e.value
        assert len(peers) == 3, "no call without a certificate reached the server"
    with pytest.raises(ValueError):
        sea.Client("localhost:1", certificate_chain=cert)
