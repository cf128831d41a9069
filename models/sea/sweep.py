"""β and α sensitivity on the Seen validation set (`Seen/valset`, never the test set).

    python -m sea.sweep --data models/data/synth-agd20k --bundle models/sea-tiny --out models/build/sweep

β (the heatmap threshold, `F_β`) is applied at inference, so its sweep scores each given
bundle's maps thresholded at each β. α (the `L_cos` margin) is a training setting: each value trains the
config anew for `--epochs` (fewer than the shipped run, to keep the sweep affordable; the
figures compare the values with each other, not with the shipped model). Writes `sweep.json`
and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .bundle import Bundle
from .config import load_config
from .eval import evaluate
from .common import load_checkpoint
from .train import train

FIGURES = ("top1_KLD", "top1_SIM", "top1_NSS", "centre_KLD", "T_a@1", "T_o@1")


def beta_sweep(bundles: list[Path], data: Path, betas: list[float]) -> list[dict]:
    rows = []
    for bundle in bundles:
        for beta in [None, *betas]:
            r = evaluate(Bundle(bundle), data, "Seen", subset="valset", beta=beta)
            rows.append({"bundle": str(bundle), "beta": beta, "images": r["images"],
                         **{k: r["overall"][k] for k in FIGURES}})
    return rows


def alpha_sweep(config: str, data: Path, out: Path, alphas: list[float], epochs: int) -> list[dict]:
    from . import export as ex

    rows = []
    for alpha in alphas:
        run = out / f"alpha-{alpha}"
        cfg = load_config(config, {"loss.alpha": alpha, "train.epochs": epochs})
        train(cfg, data, run, log=lambda s: None)
        model, ck, tok = load_checkpoint(run / "checkpoint.pt")
        prov = {"synthetic": True, "data": str(data), "split": "Seen", "config": ck["config"], "metrics": [],
                "version": "sweep", "description": f"alpha sweep, alpha={alpha} (not a release)"}
        ex.export(model, tok, run / "bundle", ck["actions"], ck["objects"], [tuple(p) for p in ck["pairs"]], prov,
                  None, "Seen", int8=False)
        r = evaluate(Bundle(run / "bundle"), data, "Seen", subset="valset")
        rows.append({"alpha": alpha, "epochs": epochs, "images": r["images"], **{k: r["overall"][k] for k in FIGURES}})
    return rows


def table(rows: list[dict], key: str) -> str:
    head = f"| run | {key} | " + " | ".join(FIGURES) + " |"
    lines = [head, "|" + "---|" * (len(FIGURES) + 2)]
    for r in rows:
        name = "before β" if r[key] is None else r[key]
        run = r.get("bundle", f"{r.get('epochs')} epochs")
        lines.append(f"| {run} | {name} | " + " | ".join(f"{r[k]:.3f}" for k in FIGURES) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--bundle", type=Path, nargs="+", default=[Path("models/sea-tiny")],
                   help="the bundles whose β is swept")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--config", default="tiny")
    p.add_argument("--betas", type=float, nargs="*", default=[0.25, 0.5, 0.75])
    p.add_argument("--alphas", type=float, nargs="*", default=[0.0, 0.2, 0.5])
    p.add_argument("--epochs", type=int, default=4, help="training epochs per α value")
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    res = {"beta": beta_sweep(a.bundle, a.data, a.betas)}
    print(table(res["beta"], "beta"))
    res["alpha"] = alpha_sweep(a.config, a.data, a.out, a.alphas, a.epochs) if a.alphas else []
    if res["alpha"]:
        print(table(res["alpha"], "alpha"))
    (a.out / "sweep.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
