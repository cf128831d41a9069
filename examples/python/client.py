"""sea-serve gRPC client: unary and streaming prediction with the sea_client library.

    pip install clients/python                      # from the repository root
    python examples/python/client.py --addr 127.0.0.1:50051 IMAGE [IMAGE...] [--stream]
    python examples/python/client.py IMAGE --action pour          # which object, and where?
    python examples/python/client.py IMAGE --text "I will hold the cup"
"""

from __future__ import annotations

import argparse
from pathlib import Path

import sea_client


def show(name: str, a: sea_client.Answer) -> None:
    print(f"{name} ({a.width}x{a.height})")
    for i in a.intentions:
        peak = f" peak {i.heatmap.peak}" if i.heatmap else ""
        unlisted = "" if i.known_pair else "  (a pair the model does not list)"
        print(f"  {i.rank}. {i.caption}  {i.score:.3f}{peak}{unlisted}")
    if a.query:
        peak = f" peak {a.query.heatmap.peak}" if a.query.heatmap else ""
        print(f"  text {a.query.text!r}{peak}; nearest captions:")
        for n in a.query.nearest:
            print(f"    {n.caption}  {n.similarity:.3f}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("images", nargs="+", type=Path)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--api-key", default=None, help="the server's --api-key")
    ap.add_argument("--top-k", type=int, default=3)
    ap.add_argument("--stream", action="store_true", help="send all images on one PredictStream call")
    ap.add_argument("--action", default=None, help="rank only this action's pairs (e.g. pour)")
    ap.add_argument("--object", default=None, help="rank only this object's pairs (e.g. cup)")
    ap.add_argument("--text", default=None, help="free text to locate, e.g. 'I will hold the cup'")
    ap.add_argument("--ranking", default="joint", choices=["joint", "heads"])
    a = ap.parse_args(argv)
    options = dict(top_k=a.top_k, action=a.action, object=a.object, text=a.text, ranking=a.ranking)
    with sea_client.Client(a.addr, api_key=a.api_key) as c:
        if a.stream:
            for r in c.stream(a.images, **options):
                name = str(a.images[r.frame_id])
                if r.ok:
                    show(name, r.answer)
                else:
                    print(f"{name}: error {r.error.code}: {r.error.message}")
        else:
            for p in a.images:
                try:
                    show(str(p), c.predict(p, **options))
                except sea_client.SeaError as e:
                    print(f"{p}: error {e.code}: {e.message}")


if __name__ == "__main__":
    main()
