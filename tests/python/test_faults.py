"""Faults inside the model path, injected with real bundles: sea-tiny's vision network edited
so that it fails on batches of two or more images (a Reshape to one image feeds an output),
and the same bundle with its network file deleted so the instance cannot be rebuilt."""

import concurrent.futures
import hashlib
import json
import shutil
import urllib.error
import urllib.request

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from conftest import BUNDLE, TIMEOUT, Server, metric, status, wait_for

IMAGE = (BUNDLE / "golden" / "case0.jpg").read_bytes()


def fail_on_batches(bundle):
    """Rewrites bundle/vision.onnx: action_logits + 0 · sum(reshape(image, [1, 3·H·W])),
    which ONNX Runtime can only compute for a batch of one."""
    path = bundle / "vision.onnx"
    model = onnx.load(path)
    graph = model.graph
    for node in graph.node:
        node.output[:] = ["inner_logits" if o == "action_logits" else o for o in node.output]
        node.input[:] = ["inner_logits" if i == "action_logits" else i for i in node.input]
    graph.initializer.extend([
        numpy_helper.from_array(np.array([1, 3 * 128 * 128], dtype=np.int64), "one_image"),
        numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero"),
    ])
    graph.node.extend([
        helper.make_node("Reshape", ["image", "one_image"], ["flat"]),
        helper.make_node("ReduceSum", ["flat"], ["total"], keepdims=0),
        helper.make_node("Mul", ["total", "zero"], ["nothing"]),
        helper.make_node("Add", ["inner_logits", "nothing"], ["action_logits"]),
    ])
    onnx.save(model, path)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["files"]["vision"]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture(scope="module")
def faulty(sea_serve_binary, tmp_path_factory):
    bundle = tmp_path_factory.mktemp("faulty") / "bundle"
    shutil.copytree(BUNDLE, bundle)
    fail_on_batches(bundle)
    # A batch closes when it holds two images, or 5 s after its first: two requests sent
    # together share one however loaded the machine (a lone request waits the 5 s).
    with Server(sea_serve_binary, "--max-batch-size", "2", "--max-queue-delay-us", "5000000", bundle=bundle) as server:
        yield bundle, server.http


def predict(http):
    req = urllib.request.Request(f"http://{http}/v1/affordance?heatmap=none", data=IMAGE,
                                 headers={"content-type": "image/jpeg"})
    try:
        with urllib.request.urlopen(req, timeout=TIMEOUT) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def two_together(http):
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        return list(pool.map(lambda _: predict(http), range(2)))


def test_a_failed_batch_fails_its_requests_and_the_instance_is_rebuilt(faulty):
    _, http = faulty
    for code, body in two_together(http):
        assert code == 500, body
        assert body["error"]["code"] == "inference_failed" and "Reshape" in body["error"]["message"], body
    code, body = predict(http)  # a batch of one: the rebuilt instance answers
    assert code == 200, body
    assert metric(http, 'sea_inference_failures_total{kind="error"}') == 1
    assert metric(http, 'sea_instance_rebuilds_total{result="ok"}') == 1
    assert metric(http, "sea_instances_up") == 1
    assert status(f"http://{http}/readyz") == 200 and metric(http, "sea_ready") == 1


def test_an_instance_that_cannot_be_rebuilt_takes_readiness_down(faulty):
    bundle, http = faulty
    (bundle / "vision.onnx").unlink()
    assert all(code == 500 for code, _ in two_together(http))
    wait_for(lambda: status(f"http://{http}/readyz") == 503, "readiness reflecting the instance down")
    assert status(f"http://{http}/v2/models/sea-tiny/ready") != 200
    wait_for(lambda: metric(http, 'sea_instance_rebuilds_total{result="failed"}') >= 3, "three failed rebuilds")
    code, body = predict(http)
    assert code == 503 and body["error"]["code"] == "not_ready", body
    assert "out of service" in body["error"]["message"] and "vision.onnx" in body["error"]["message"], body
    assert metric(http, "sea_instances_up") == 0
    assert metric(http, "sea_ready") == 0  # the gauge (and gRPC health) follow, not only /readyz
