"""Fixtures of the server's Python tests (run with the small test venv:
scripts/setup-test-venv.sh): the sea-serve binary, a real server (`support.Server`), and
helpers that bound every wait and every gRPC call."""

import importlib
import shutil
import subprocess
import sys
import time
import urllib.request

import grpc
import pytest
from support import BUNDLE, REPO, Server, sea_serve_binary, status  # noqa: F401
from support import pytest_runtest_logstart, pytest_runtest_makereport  # noqa: F401

TIMEOUT = 60  # seconds: the deadline of a client call, and of a wait for a condition


@pytest.fixture(scope="module")
def sea_server(sea_serve_binary) -> Server:
    """A real `sea-serve serve` with models/sea-tiny, ready; killed at the end."""
    with Server(sea_serve_binary) as server:
        yield server


@pytest.fixture(scope="session")
def sea_client_pkg(tmp_path_factory):
    """The `sea_client` package as a user gets it: a wheel built (stubs generated) from a
    clean copy of clients/python and proto/, installed into a folder of its own and
    imported from there."""
    root = tmp_path_factory.mktemp("sea-client")
    src, wheels, site = root / "src", root / "wheels", root / "site"
    junk = shutil.ignore_patterns("_pb", "build", "dist", "proto", "*.egg-info", "__pycache__")
    shutil.copytree(REPO / "clients" / "python", src / "clients" / "python", ignore=junk)
    shutil.copytree(REPO / "proto", src / "proto")
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]

    def run(*args: str) -> None:
        done = subprocess.run(pip + list(args), capture_output=True, text=True, timeout=TIMEOUT)
        assert done.returncode == 0, f"pip {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}"

    run("wheel", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(src / "clients" / "python"))
    run("install", "--no-deps", "--no-index", "--target", str(site), *map(str, wheels.glob("*.whl")))
    assert not (src / "clients" / "python" / "sea_client" / "_pb").exists(), "stubs generated into the source tree"
    assert [p.name for p in wheels.glob("*.whl")] == ["sea_client-0.1.0-py3-none-any.whl"]
    sys.path.insert(0, str(site))
    pkg = importlib.import_module("sea_client")
    assert pkg.__file__.startswith(str(site)), pkg.__file__
    assert (site / "sea_client" / "_pb" / "affordance_pb2.py").is_file()
    assert (site / "sea_client" / "_pb" / "affordance_pb2_grpc.py").is_file()
    return pkg


def wait_for(condition, what: str, timeout: float = TIMEOUT) -> None:
    """Polls `condition` until it holds; fails with `what` after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"{what} (waited {timeout} s)"
        time.sleep(0.05)


def metric(http: str, series: str) -> float:
    """The sum of the samples of `series` (`name` or `name{label="value",...}`, a subset of
    the labels) on the server's /metrics."""
    text = urllib.request.urlopen(f"http://{http}/metrics", timeout=TIMEOUT).read().decode()
    name, _, labels = series.partition("{")
    wanted = [label for label in labels.rstrip("}").split(",") if label]
    total = 0.0
    for line in text.splitlines():
        head, _, value = line.rpartition(" ")
        if head.split("{")[0] == name and all(w in head for w in wanted):
            total += float(value)
    return total


class _Deadline(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
                grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    def _call(self, continuation, details, request):
        return continuation(details if details.timeout else details._replace(timeout=TIMEOUT), request)

    intercept_unary_unary = intercept_unary_stream = intercept_stream_unary = intercept_stream_stream = _call


def with_deadline(channel: grpc.Channel) -> grpc.Channel:
    """`channel` with a TIMEOUT deadline on every call that sets none."""
    return grpc.intercept_channel(channel, _Deadline())
