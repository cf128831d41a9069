"""Open Inference Protocol v2 against the real sea-serve binary, with the unmodified Triton
client (`tritonclient`, HTTP and gRPC): health, metadata, inference with binary data and
with JSON, bad input, agreement with the native API on the same image, and the model
repository and configuration extensions on a two-model repository."""

import functools
import json
import shutil
import urllib.request

import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from tritonclient.utils import InferenceServerException

from conftest import REPO, TIMEOUT, Server

GOLDEN = REPO / "models" / "sea-tiny" / "golden"
MODEL = "sea-tiny"


@pytest.fixture(scope="module")
def server(sea_server):
    return sea_server.http, sea_server.grpc


class GrpcClient:
    """tritonclient's gRPC client with a TIMEOUT deadline on every call (its default is none;
    its HTTP client's connection and network timeouts default to 60 s)."""

    def __init__(self, url: str):
        self._client = tgrpc.InferenceServerClient(url=url)

    def __getattr__(self, name):
        return functools.partial(getattr(self._client, name), client_timeout=TIMEOUT)


def images() -> list[bytes]:
    return [(GOLDEN / f"case{i}.jpg").read_bytes() for i in (0, 1)]


def native_top(http: str, image: bytes, k: int) -> list[dict]:
    req = urllib.request.Request(f"http://{http}/v1/affordance?top_k={k}&heatmap=none", data=image,
                                 headers={"content-type": "image/jpeg"})
    return json.loads(urllib.request.urlopen(req, timeout=TIMEOUT).read())["predictions"]


def check_result(result, http: str):
    captions = result.as_numpy("captions")
    scores = result.as_numpy("scores")
    heat = result.as_numpy("heatmap")
    assert captions.shape == (2, 3) and scores.shape == (2, 3) and heat.shape == (2, 128, 128)
    assert result.as_numpy("actions").shape == (2, 3)
    for row, image in enumerate(images()):
        native = native_top(http, image, 3)
        got = [c.decode() if isinstance(c, bytes) else c for c in captions[row]]
        assert got == [p["caption"] for p in native]
        assert np.allclose(scores[row], [p["score"] for p in native], atol=1e-6)
        assert np.all(np.diff(scores[row]) <= 0)
    # min-max normalised, thresholded at β = 0.5: zeros, or values in [β, 1]
    assert heat.max() == pytest.approx(1.0, abs=1e-6)
    assert np.all((heat == 0) | ((heat >= 0.5 - 1e-6) & (heat <= 1 + 1e-6)))


def test_http_client(server):
    http, _ = server
    c = thttp.InferenceServerClient(url=http)
    assert c.is_server_live() and c.is_server_ready() and c.is_model_ready(MODEL)
    assert c.get_server_metadata()["name"] == "sea-serve"
    meta = c.get_model_metadata(MODEL)
    assert [i["name"] for i in meta["inputs"]] == ["image"] and meta["inputs"][0]["datatype"] == "BYTES"
    assert {o["name"] for o in meta["outputs"]} == {"actions", "objects", "captions", "scores", "heatmap", "query_heatmap"}
    assert next(o for o in meta["outputs"] if o["name"] == "heatmap")["shape"] == [-1, 128, 128]

    for binary in (True, False):
        inp = thttp.InferInput("image", [2], "BYTES")
        inp.set_data_from_numpy(np.array(images(), dtype=np.object_), binary_data=True)
        outs = [thttp.InferRequestedOutput(n, binary_data=binary) for n in ("actions", "captions", "scores", "heatmap")]
        check_result(c.infer(MODEL, [inp], outputs=outs, parameters={"top_k": 3}, request_id="r1"), http)

    bad = thttp.InferInput("image", [1], "BYTES")
    bad.set_data_from_numpy(np.array([b"not an image"], dtype=np.object_), binary_data=True)
    with pytest.raises(InferenceServerException) as e:
        c.infer(MODEL, [bad])
    assert "400" in str(e.value.status()) and "not an image" in e.value.message()
    with pytest.raises(InferenceServerException) as e:
        c.get_model_metadata("no-such-model")
    assert "404" in str(e.value.status())
    assert c.is_server_ready()


def test_grpc_client(server):
    http, grpc_addr = server
    c = GrpcClient(grpc_addr)
    assert c.is_server_live() and c.is_server_ready() and c.is_model_ready(MODEL)
    assert c.get_server_metadata().name == "sea-serve"
    meta = c.get_model_metadata(MODEL)
    assert [i.name for i in meta.inputs] == ["image"]
    assert {o.name for o in meta.outputs} == {"actions", "objects", "captions", "scores", "heatmap", "query_heatmap"}

    inp = tgrpc.InferInput("image", [2], "BYTES")
    inp.set_data_from_numpy(np.array(images(), dtype=np.object_))
    outs = [tgrpc.InferRequestedOutput(n) for n in ("actions", "captions", "scores", "heatmap")]
    check_result(c.infer(MODEL, [inp], outputs=outs, parameters={"top_k": 3}, request_id="r2"), http)

    # An intent query through the unmodified client: request parameters and query_heatmap.
    outs = [tgrpc.InferRequestedOutput(n) for n in ("actions", "query_heatmap")]
    r = c.infer(MODEL, [inp], outputs=outs, parameters={"action": "open", "text": "I will open the bottle", "top_k": 3})
    assert {a.decode() if isinstance(a, bytes) else a for a in r.as_numpy("actions").ravel()} == {"open"}
    q = r.as_numpy("query_heatmap")
    assert q.shape == (2, 128, 128) and q.max() == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(InferenceServerException) as e:
        c.infer(MODEL, [inp], parameters={"action": "juggle"})
    assert e.value.status() == "StatusCode.INVALID_ARGUMENT" and "unknown action" in e.value.message()

    bad = tgrpc.InferInput("image", [1], "BYTES")
    bad.set_data_from_numpy(np.array([b"not an image"], dtype=np.object_))
    with pytest.raises(InferenceServerException) as e:
        c.infer(MODEL, [bad])
    assert e.value.status() == "StatusCode.INVALID_ARGUMENT"
    with pytest.raises(InferenceServerException) as e:
        c.infer("no-such-model", [inp])
    assert e.value.status() == "StatusCode.NOT_FOUND"
    assert c.is_server_ready()


def test_every_listed_output_can_be_requested(server):
    """Generic OIP tools ask for every output the metadata lists: without a `text` parameter
    `query_heatmap` comes back empty ([B, 0, 0]), on both transports, and the rest as usual."""
    http, grpc_addr = server
    hc, gc = thttp.InferenceServerClient(url=http), GrpcClient(grpc_addr)
    names = [o["name"] for o in hc.get_model_metadata(MODEL)["outputs"]]
    assert "query_heatmap" in names
    assert next(o for o in hc.get_model_metadata(MODEL)["outputs"] if o["name"] == "query_heatmap")["shape"] == [-1, -1, -1]
    for client, mod in ((hc, thttp), (gc, tgrpc)):
        inp = mod.InferInput("image", [2], "BYTES")
        inp.set_data_from_numpy(np.array(images(), dtype=np.object_))
        r = client.infer(MODEL, [inp], outputs=[mod.InferRequestedOutput(n) for n in names], parameters={"top_k": 3})
        assert r.as_numpy("query_heatmap").shape == (2, 0, 0), mod.__name__
        assert r.as_numpy("heatmap").shape == (2, 128, 128), mod.__name__
        assert r.as_numpy("captions").shape == (2, 3), mod.__name__


@pytest.fixture(scope="module")
def repository_server(sea_serve_binary, tmp_path_factory):
    """`--model-control explicit` over a repository of two copies of sea-tiny, alpha loaded."""
    root = tmp_path_factory.mktemp("repository")
    for name in ("alpha", "beta"):
        shutil.copytree(REPO / "models" / "sea-tiny", root / name / "1", ignore=shutil.ignore_patterns("golden"))
    with Server(sea_serve_binary, "--model-repository", str(root), "--model-control", "explicit",
                "--load-model", "alpha", bundle=None) as server:
        yield server.http, server.grpc


def one_image(module):
    inp = module.InferInput("image", [1], "BYTES")
    inp.set_data_from_numpy(np.array(images()[:1], dtype=np.object_))
    return [inp]


def test_http_repository_and_config(repository_server):
    http, _ = repository_server
    c = thttp.InferenceServerClient(url=http)
    states = {(m["name"], m["version"]): m["state"] for m in c.get_model_repository_index()}
    assert states == {("alpha", "1"): "READY", ("beta", "1"): "UNAVAILABLE"}
    assert c.is_model_ready("alpha") and not c.is_model_ready("beta")
    c.load_model("beta")
    assert c.is_model_ready("beta") and c.is_model_ready("beta", "1")
    config = c.get_model_config("beta")
    assert config["name"] == "beta" and config["max_batch_size"] == 8
    assert config["input"] == [{"name": "image", "data_type": "TYPE_STRING", "dims": [1]}]
    assert {"name": "heatmap", "data_type": "TYPE_FP32", "dims": [128, 128]} in config["output"]
    assert config["dynamic_batching"]["max_queue_delay_microseconds"] == 0
    assert (config["dynamic_batching"]["priority_levels"], config["dynamic_batching"]["default_priority_level"]) == (2, 1)
    assert c.infer("beta", one_image(thttp)).as_numpy("captions").shape == (1, 5)
    c.unload_model("beta")
    assert not c.is_model_ready("beta") and c.is_model_ready("alpha")
    with pytest.raises(InferenceServerException) as e:
        c.infer("beta", one_image(thttp))
    assert "404" in str(e.value.status()) and "alpha" in e.value.message()


def test_grpc_repository_and_config(repository_server):
    _, grpc_addr = repository_server
    c = GrpcClient(grpc_addr)
    index = c.get_model_repository_index()
    assert {(m.name, m.version, m.state) for m in index.models} == {("alpha", "1", "READY"), ("beta", "1", "UNAVAILABLE")}
    c.load_model("beta")
    assert c.is_model_ready("beta")
    config = c.get_model_config("beta").config
    assert config.name == "beta" and config.max_batch_size == 8
    assert [(i.name, list(i.dims)) for i in config.input] == [("image", [1])]
    assert config.instance_group[0].count == 1
    # Triton's own model_config.proto reads our priority fields.
    assert (config.dynamic_batching.priority_levels, config.dynamic_batching.default_priority_level) == (2, 1)
    assert c.infer("beta", one_image(tgrpc)).as_numpy("scores").shape == (1, 5)
    c.unload_model("beta")
    assert not c.is_model_ready("beta")
    with pytest.raises(InferenceServerException) as e:
        c.get_model_config("beta")
    assert e.value.status() == "StatusCode.NOT_FOUND"
    with pytest.raises(InferenceServerException) as e:
        c.load_model("gamma")
    assert e.value.status() == "StatusCode.NOT_FOUND"
