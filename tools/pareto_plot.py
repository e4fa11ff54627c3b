"""Accuracy against cost of evaluation runs: one point per run, one line of points per split.

Reads each run's ``summary.json`` (``particlepose evaluate --out DIR``), labels it with its steps,
particles and ICP iterations × model points, and plots ACC-0.1 by score against seconds per target, with each
split's Pareto front (no other run both faster and more accurate) drawn through its points.
``--seconds LABEL=S`` replaces a label's time by one taken alike for every setting
(``tools/time_configs.py``), where the runs themselves ran beside other jobs.

    python tools/pareto_plot.py --out docs/images/steps_pareto.png --seconds "50×20, ICP 10×512=0.23" ... \\
        --split eval_hemi runs/a runs/b ... --split val_occ runs/c runs/d ...
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def run_point(folder: Path) -> tuple[str, float, float]:
    """``(label, seconds per target, ACC-0.1 by score)`` of one evaluation run."""
    summary = json.loads((folder / "summary.json").read_text())
    s = summary["settings"]
    icp = s.get("refine")
    label = f"{s['steps']}×{s['particles']}"
    label += f", ICP {icp['iterations']}×{icp['model_points']}" if icp else ", no ICP"
    return label, summary["seconds_per_target"], summary["rules"]["score"]["mean"]["acc"]


def pareto(points: list[tuple[str, float, float]]) -> list[tuple[str, float, float]]:
    """The points no other point beats in both time (lower) and accuracy (higher), by time."""
    return sorted((p for p in points if not any(q[1] <= p[1] and q[2] >= p[2] and q != p for q in points)),
                  key=lambda p: p[1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--split", nargs="+", action="append", required=True, metavar=("NAME", "RUN"),
                   help="a split's name and its evaluation folders")
    p.add_argument("--seconds", nargs="*", default=[], metavar="LABEL=S", help="seconds per target by label")
    args = p.parse_args(argv)
    seconds = {k: float(v) for k, v in (item.rsplit("=", 1) for item in args.seconds)}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, *folders in args.split:
        points = [(label, seconds.get(label, x), y) for label, x, y in (run_point(Path(f)) for f in folders)]
        front = pareto(points)
        line, = ax.plot([q[1] for q in front], [100 * q[2] for q in front], "-", lw=1, alpha=0.6)
        ax.plot([q[1] for q in points], [100 * q[2] for q in points], "o", color=line.get_color(), label=name)
        for label, x, y in points:
            ax.annotate(label, (x, 100 * y), textcoords="offset points", xytext=(4, 3), fontsize=7)
            print(f"{name:<10} {label:<16} {x:6.3f} s/target  {100 * y:5.1f}%{'  front' if (label, x, y) in front else ''}")
    ax.set_xlabel("seconds per target (2 CPU cores)")
    ax.set_ylabel("ACC-0.1 by score (%)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
