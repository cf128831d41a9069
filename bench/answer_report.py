"""The tables of bench/answer.sh from its CSVs (markdown, to stdout).
    python bench/answer_report.py OUT_DIR CORES"""

import collections
import csv
import statistics as st
import sys
from pathlib import Path


def rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def main() -> None:
    out, cores = Path(sys.argv[1]), int(sys.argv[2])
    model = rows(out / "model.csv")
    best = {w: max(float(r["images_per_s"]) for r in model if r["when"] == w) for w in ("before", "after")}
    model_ips = st.mean(best.values())
    floor = {(r["image"], r["variant"]): float(r["ms"]) for r in rows(out / "floor.csv")}
    images = list(dict.fromkeys(r["image"] for r in rows(out / "floor.csv")))
    ceiling = {i: 1 / (floor[(i, "same-scale")] / 1000 / cores + 1 / model_ips) for i in images}
    print(f"Model alone at its best batch: {best['before']:.0f} images/s before the servers, "
          f"{best['after']:.0f} after (mean {model_ips:.0f}); {cores} cores.\n")

    load = collections.defaultdict(dict)
    for r in rows(out / "load.csv"):
        load[(r["binary"], r["model"], r["system"])][r["concurrency"]] = r
    binaries = list(dict.fromkeys(r["binary"] for r in rows(out / "load.csv")))
    print("| photo | binary | options | req/s at 16 | ceiling | ratio | p50 at 1 ms | p99 at 16 ms |")
    print("|---|---|---|---|---|---|---|---|")
    for i in images:
        for b in binaries:
            for system, label in (("sea-serve", "default"), ("sea-serve grid", "grid")):
                r = load.get((b, i, system))
                if not r:
                    continue
                rps = float(r["16"]["throughput_rps"])
                print(f"| {i} | {b} | {label} | {rps:.1f} | {ceiling[i]:.0f} | {rps / ceiling[i]:.2f} "
                      f"| {float(r['1']['p50_ms']):.2f} | {float(r['16']['p99_ms']):.1f} |")

    print("\n| photo | binary | options | preprocess ms | inference ms | postprocess ms | answer bytes | coverage |")
    print("|---|---|---|---|---|---|---|---|")
    stages = rows(out / "stages.csv")
    for i in images:
        for r in (r for r in stages if r["image"] == i):
            print(f"| {i} | {r['binary']} | {r['label']} | {r['preprocess_ms']} | {r['inference_ms']} "
                  f"| {r['postprocess_ms']} | {int(r['answer_bytes']):,} | {r['coverage']} |")

    print("\n| photo | binary | server preprocess ms | Pillow, same DCT scale | ratio | Pillow's own draft |")
    print("|---|---|---|---|---|---|")
    for i in images:
        for r in (r for r in stages if r["image"] == i and r["label"] == "default"):
            same, own = floor[(i, "same-scale")], floor[(i, "pillow-draft")]
            pre = float(r["preprocess_ms"])
            print(f"| {i} | {r['binary']} | {pre:.2f} | {same:.2f} | {pre / same:.2f} | {own:.2f} |")

    print("\n| photo | binary | options | frames | errors | p50 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|")
    for r in rows(out / "stream.csv"):
        print(f"| {r['image']} | {r['binary']} | {r['label']} | {r['frames']} at {r['fps']} fps | {r['errors']} "
              f"| {r['p50_ms']} | {r['p99_ms']} |")


if __name__ == "__main__":
    main()
