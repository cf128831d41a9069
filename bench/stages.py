"""Per-stage server time of one request at a time (the server's own `timing_ms`), median of
N sequential requests per image: preprocess / queue / inference / postprocess, ms; the
answer's size in bytes and the top-1 heatmap's coverage (its share above β).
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
    print("label,image,preprocess_ms,queue_ms,inference_ms,postprocess_ms,answer_bytes,coverage")
    for img in a.images:
        body = img.read_bytes()
        rows, size, coverage = [], 0, ""
        for _ in range(a.n):
            req = urllib.request.Request(a.url + a.query, data=body, headers={"content-type": "image/jpeg"})
            answer = urllib.request.urlopen(req, timeout=60).read()
            v = json.loads(answer)
            rows.append(v["timing_ms"])
            size = len(answer)
            top = v["predictions"][0].get("heatmap")
            coverage = f"{top['coverage']:.3f}" if top else ""
        med = {k: statistics.median(r[k] for r in rows[3:]) for k in rows[0]}
        print(f"{a.label},{img.stem},{med['preprocess']:.2f},{med['queue']:.2f},{med['inference']:.2f},{med['postprocess']:.2f},{size},{coverage}")


if __name__ == "__main__":
    main()
