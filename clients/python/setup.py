"""Builds sea-client: generates the gRPC stubs of sea.v1 into sea_client/_pb at build time.

The schema is the repository's proto/sea/v1/affordance.proto (../../proto from here) or,
in an sdist, the copy made beside this file (proto/). The generated
`from sea.v1 import affordance_pb2` import is made relative, so the stubs never clash with
another package named `sea` (the model toolchain's).
"""

from __future__ import annotations

import functools
import re
import shutil
import tempfile
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
PROTO = Path("sea") / "v1" / "affordance.proto"
PB_PACKAGE = Path("sea_client") / "_pb"


def proto_root() -> Path:
    """The repository's proto/ when building from a checkout, else the sdist's copy."""
    for root in (HERE.parent.parent / "proto", HERE / "proto"):
        if (root / PROTO).is_file():
            return root
    raise FileNotFoundError(f"{PROTO} found neither in ../../proto nor in proto/ beside {HERE}")


@functools.lru_cache(maxsize=None)
def stubs() -> dict[str, str]:
    """The generated modules (file name -> text), their imports made relative."""
    from grpc_tools import protoc

    root = proto_root()
    with tempfile.TemporaryDirectory(prefix="sea-client-stubs-") as out:
        args = ["grpc_tools.protoc", f"-I{root}", f"-I{_well_known_protos()}",
                f"--python_out={out}", f"--pyi_out={out}", f"--grpc_python_out={out}", str(PROTO)]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {root / PROTO}")
        generated = Path(out) / PROTO.parent
        files = {p.name: p.read_text() for p in sorted(generated.iterdir()) if p.suffix in (".py", ".pyi")}
    absolute = re.compile(r"^from sea\.v1 import (\w+)", re.M)
    files = {name: absolute.sub(r"from . import \1", text) for name, text in files.items()}
    files["__init__.py"] = '"""Generated at build time from proto/sea/v1/affordance.proto (not committed)."""\n'
    return files


def _well_known_protos() -> str:
    import grpc_tools

    return str(Path(grpc_tools.__file__).parent / "_proto")


def requirements() -> list[str]:
    """grpcio and protobuf at least as new as the generated stubs demand, and the rest."""
    files = stubs()
    grpc_min = re.search(r"GRPC_GENERATED_VERSION = '([\d.]+)'", files.get("affordance_pb2_grpc.py", ""))
    pb = re.search(r"ValidateProtobufRuntimeVersion\(\s*_runtime_version\.Domain\.PUBLIC,\s*(\d+),\s*(\d+),\s*(\d+)",
                   files["affordance_pb2.py"])
    grpc_req = f"grpcio>={grpc_min.group(1)},<2" if grpc_min else "grpcio>=1.66,<2"
    if pb:
        major, minor, patch = (int(v) for v in pb.groups())
        pb_req = f"protobuf>={major}.{minor}.{patch},<{major + 1}"
    else:
        pb_req = "protobuf>=5.26,<7"
    return [grpc_req, pb_req, "numpy>=1.24", "pillow>=9.1", "httpx>=0.24,<1"]


class BuildPy(build_py):
    """build_py that writes the generated stubs into the build (and, editable, the source tree)."""

    def run(self) -> None:
        super().run()
        targets = [Path(self.build_lib) / PB_PACKAGE]
        if getattr(self, "editable_mode", False):
            targets.append(HERE / PB_PACKAGE)
        for target in targets:
            target.mkdir(parents=True, exist_ok=True)
            for name, text in stubs().items():
                (target / name).write_text(text)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return super().get_outputs(include_bytecode) + [
            str(Path(self.build_lib) / PB_PACKAGE / name) for name in stubs()]


class Sdist(sdist):
    """sdist that ships a copy of the schema (proto/), which this file falls back to."""

    def run(self) -> None:
        src = proto_root() / PROTO
        dst = HERE / "proto" / PROTO
        if src.resolve() != dst.resolve():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
        super().run()


setup(install_requires=requirements(), cmdclass={"build_py": BuildPy, "sdist": Sdist})
