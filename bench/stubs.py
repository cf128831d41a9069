"""The sea.v1 stubs for the hand-written grpcio benchmarks (bench/stream.py), generated at
start-up from proto/sea/v1/affordance.proto (grpc_tools.protoc): no client library between
the benchmark and grpcio."""

from __future__ import annotations

import atexit
import importlib
import shutil
import sys
import tempfile
from pathlib import Path

PROTO_ROOT = Path(__file__).resolve().parents[1] / "proto"


def load_stubs(proto_root: Path = PROTO_ROOT):
    """(messages module, services module) generated into a temporary folder."""
    from grpc_tools import protoc

    out = Path(tempfile.mkdtemp(prefix="sea-stubs-"))
    atexit.register(shutil.rmtree, out, ignore_errors=True)
    proto = "sea/v1/affordance.proto"
    rc = protoc.main(["protoc", f"-I{proto_root}", f"--python_out={out}", f"--grpc_python_out={out}", proto])
    if rc != 0:
        raise RuntimeError(f"protoc failed on {proto_root / proto}")
    for pkg in (out / "sea", out / "sea" / "v1"):
        (pkg / "__init__.py").touch()
    # The generated package is named `sea` like the model toolchain's: import it aside.
    ours = lambda name: name == "sea" or name.startswith("sea.")  # noqa: E731
    saved = {k: v for k, v in sys.modules.items() if ours(k)}
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(out))
    try:
        pb2 = importlib.import_module("sea.v1.affordance_pb2")
        pb2_grpc = importlib.import_module("sea.v1.affordance_pb2_grpc")
    finally:
        sys.path.remove(str(out))
        for k in [k for k in sys.modules if ours(k)]:
            del sys.modules[k]
        sys.modules.update(saved)
    return pb2, pb2_grpc

