"""Per-stage server time of one request at a time (the server's own `timing_ms`), median of
N sequential requests per image: preprocess / queue / inference / postprocess, ms.
    python bench/stages.py http://127.0.0.1:18080/v1/affordance IMAGE... [--n 40] [--query ...]"""

import argparse
import json
import statistics
import urllib.request
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("url")
    p.add_argument("images", nargs="+", type=Path)
    p.add_argument("--n", type=int, default=40)
    p.add_argument("--query", default="")
    p.add_argument("--label", default="")
    a = p.parse_args()
    print("label,image,preprocess_ms,queue_ms,inference_ms,postprocess_ms")
    for img in a.images:
        body = img.read_bytes()
        rows = []
        for _ in range(a.n):
            req = urllib.request.Request(a.url + a.query, data=body, headers={"content-type": "image/jpeg"})
            rows.append(json.load(urllib.request.urlopen(req))["timing_ms"])
        med = {k: statistics.median(r[k] for r in rows[3:]) for k in rows[0]}
        print(f"{a.label},{img.stem},{med['preprocess']:.2f},{med['queue']:.2f},{med['inference']:.2f},{med['postprocess']:.2f}")


if __name__ == "__main__":
    main()
