"""Ratio tables and the throughput / p99 plot from bench/run.sh's CSV files."""

import csv
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

out = Path(sys.argv[1])
ceiling = list(csv.DictReader(open(out / "ceiling.csv")))
load = list(csv.DictReader(open(out / "load.csv")))
models = sorted({r["model"] for r in load}, key=lambda m: ["tiny", "base", "base-int8"].index(m) if m in ("tiny", "base", "base-int8") else 9)

lines = []
for m in models:
    ceil = {int(r["batch"]): r for r in ceiling if r["model"] == m}
    best_b = max(ceil, key=lambda b: float(ceil[b]["images_per_s"]))
    best = float(ceil[best_b]["images_per_s"])
    b1 = float(ceil[1]["latency_ms_p50"])
    series = defaultdict(list)
    for r in load:
        if r["model"] == m:
            series[f"{r['system']} ({r['protocol']})"].append(r)
    sat = {k: max(v, key=lambda r: float(r["throughput_rps"])) for k, v in series.items()}
    py = sat.get("python-fastapi (http)")
    lines.append(f"### {m}\n")
    lines.append("| batch | raw ORT p50 ms | raw ORT images/s | batch-k / batch-1 throughput |")
    lines.append("|---|---|---|---|")
    for b in sorted(ceil):
        lines.append(f"| {b} | {float(ceil[b]['latency_ms_p50']):.2f} | {float(ceil[b]['images_per_s']):.1f} | "
                     f"{float(ceil[b]['images_per_s']) / float(ceil[1]['images_per_s']):.2f} |")
    lines.append("")
    top = max(int(r["concurrency"]) for r in load if r["model"] == m)
    py_top = next((x for x in series.get("python-fastapi (http)", []) if int(x["concurrency"]) == top), None)
    lines.append(f"| system | saturated req/s (at conc.) | / raw ceiling | / Python | p99 at conc. {top} ms | p99 / Python p99 (conc. {top}) | p50 at conc. 1 ms | − raw b1 ms | server cores per 1,000 req/s | peak RSS MB | errors |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for k, r in sat.items():
        c1 = next(x for x in series[k] if x["concurrency"] == "1")
        thr = float(r["throughput_rps"])
        vs_py = f"{thr / float(py['throughput_rps']):.2f}" if py else ""
        r_top = next(x for x in series[k] if int(x["concurrency"]) == top)
        p99_py = f"{float(r_top['p99_ms']) / float(py_top['p99_ms']):.2f}" if py_top else ""
        rss = max(float(x["peak_rss_mb"] or 0) for x in series[k])
        errs = sum(int(x["errors"]) for x in series[k])
        cores = f"{float(r['server_cpu_cores']) / thr * 1000:.2f}" if r["server_cpu_cores"] and thr > 0 else ""  # at saturation
        lines.append(f"| {k} | {thr:.1f} ({r['concurrency']}) | {thr / best:.3f} | {vs_py} | {float(r_top['p99_ms']):.1f} | {p99_py} | "
                     f"{float(c1['p50_ms']):.2f} | {float(c1['p50_ms']) - b1:+.2f} | {cores} | {rss:.0f} | {errs} |")
    lines.append(f"\nraw ceiling: {best:.1f} images/s at batch {best_b}; raw batch-1 p50 {b1:.2f} ms\n")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for k, v in series.items():
        xs = [int(r["concurrency"]) for r in v]
        a1.plot(xs, [float(r["throughput_rps"]) for r in v], marker="o", label=k)
        a2.plot(xs, [float(r["p99_ms"]) for r in v], marker="o", label=k)
    a1.axhline(best, ls="--", c="grey", label=f"raw ORT ceiling (batch {best_b})")
    for a, t in ((a1, "throughput (req/s)"), (a2, "p99 latency (ms)")):
        a.set_xscale("log", base=2)
        a.set_xlabel("concurrent clients")
        a.set_title(f"{m}: {t}")
        a.grid(alpha=0.3)
    a1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"{m}.png", dpi=90)
(out / "summary.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
