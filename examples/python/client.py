"""sea-serve gRPC client: unary and streaming prediction with grpcio.

    pip install -r examples/python/requirements.txt
    python examples/python/client.py --addr 127.0.0.1:50051 IMAGE [IMAGE...] [--stream]
    python examples/python/client.py IMAGE --action pour          # which object, and where?
    python examples/python/client.py IMAGE --text "I will hold the cup"

Stubs are generated at start-up from proto/sea/v1/affordance.proto (grpc_tools.protoc), so
they always match the server's schema.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import tempfile
from pathlib import Path

PROTO_ROOT = Path(__file__).resolve().parents[2] / "proto"


def load_stubs(proto_root: Path = PROTO_ROOT):
    """(messages module, services module) generated into a temporary folder."""
    from grpc_tools import protoc

    out = Path(tempfile.mkdtemp(prefix="sea-stubs-"))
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


class Client:
    """A thin wrapper over the generated stub."""

    def __init__(self, addr: str):
        import grpc

        self.pb, self.rpc = load_stubs()
        self.channel = grpc.insecure_channel(addr)
        self.stub = self.rpc.AffordanceStub(self.channel)

    def predict(self, image: bytes, top_k: int = 5, timeout: float | None = 10.0, **intent):
        """One image; `intent` may set action, object, text and ranking ("joint" | "heads")."""
        return self.stub.Predict(self.pb.PredictRequest(image=image, top_k=top_k, intent=self.intent(**intent)), timeout=timeout)

    def intent(self, action: str = "", object: str = "", text: str = "", ranking: str = "joint"):
        rank = {"joint": self.pb.RANKING_JOINT, "heads": self.pb.RANKING_HEADS}[ranking]
        return self.pb.Intent(action=action, object=object, text=text, ranking=rank)

    def stream(self, images: list[bytes], top_k: int = 5):
        frames = (self.pb.PredictRequest(image=img, top_k=top_k, frame_id=i) for i, img in enumerate(images))
        return list(self.stub.PredictStream(frames))

    def model(self):
        return self.stub.GetModel(self.pb.GetModelRequest())


def show(name: str, r) -> None:
    if r.HasField("error"):
        print(f"{name}: error {r.error.code}: {r.error.message}")
        return
    print(f"{name} ({r.width}x{r.height})")
    for p in r.predictions:
        peak = f" peak ({p.heatmap.peak.x}, {p.heatmap.peak.y})" if p.HasField("heatmap") else ""
        unlisted = "" if p.known_pair else "  (a pair the model does not list)"
        print(f"  {p.rank}. {p.caption}  {p.score:.3f}{peak}{unlisted}")
    if r.HasField("query"):
        q = r.query
        peak = f" peak ({q.heatmap.peak.x}, {q.heatmap.peak.y})" if q.HasField("heatmap") else ""
        print(f"  text {q.text!r}{peak}; nearest captions:")
        for n in q.nearest:
            print(f"    {n.caption}  {n.similarity:.3f}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", nargs="+", type=Path)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--top-k", type=int, default=3)
    ap.add_argument("--stream", action="store_true", help="send all images on one PredictStream call")
    ap.add_argument("--action", default="", help="rank only this action's pairs (e.g. pour)")
    ap.add_argument("--object", default="", help="rank only this object's pairs (e.g. cup)")
    ap.add_argument("--text", default="", help="free text to locate, e.g. 'I will hold the cup'")
    ap.add_argument("--ranking", default="joint", choices=["joint", "heads"])
    a = ap.parse_args(argv)
    c = Client(a.addr)
    data = [p.read_bytes() for p in a.images]
    if a.stream:
        for r in c.stream(data, a.top_k):
            show(str(a.images[r.frame_id]), r)
    else:
        for p, d in zip(a.images, data):
            show(str(p), c.predict(d, a.top_k, action=a.action, object=a.object, text=a.text, ranking=a.ranking))


if __name__ == "__main__":
    main()
