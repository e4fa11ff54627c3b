"""Print a markdown table of evaluation summaries: one row per ``LABEL=RUN_DIR`` (a folder with the
``summary.json`` that ``particlepose evaluate`` writes).

    python tools/evaluation_table.py "own test split=runs/own" "held-out=runs/heldout"
"""
import argparse
import json
from pathlib import Path


def row(label: str, summary: dict) -> str:
    rules = summary["rules"]
    per_object = " ".join(f"{o}:{100 * v['acc']:.0f}" for o, v in rules["score"]["per_object"].items())
    # Summaries written before 2026-12-17 have no figure up to the shape's symmetries.
    shape = f"{100 * rules['score']['shape']['mean']['acc']:.1f}%" if "shape" in rules["score"] else "–"
    return (f"| {label} | {summary['targets']} | {100 * rules['score']['mean']['acc']:.1f}% | "
            f"{100 * rules['latent']['mean']['acc']:.1f}% | {100 * rules['oracle']['mean']['acc']:.1f}% | {shape} | "
            f"{rules['score']['mean']['auc']:.3f} | {summary['seconds_per_target']:.2f} | {per_object} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    args = p.parse_args()
    print("| data | targets | ACC-0.1 score | latent | oracle | score, up to shape symmetry | AUC score | s/target | "
          "per object, by score (id:%) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for item in args.runs:
        label, _, folder = item.partition("=")
        print(row(label, json.loads((Path(folder) / "summary.json").read_text())))


if __name__ == "__main__":
    main()
