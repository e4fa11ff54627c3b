"""Print a markdown table of evaluation summaries: one row per ``LABEL=RUN_DIR`` (a folder with the
``summary.json`` that ``particlepose evaluate`` writes, one with the ``joint`` rule).

    python tools/evaluation_table.py "own test split=runs/own" "held-out=runs/heldout"
"""
import argparse
import json
from pathlib import Path


def row(label: str, summary: dict) -> str:
    rules = summary["rules"]
    per_object = " ".join(f"{o}:{100 * v['acc']:.0f}" for o, v in rules["joint"]["per_object"].items())
    acc = {rule: f"{100 * rules[rule]['mean']['acc']:.1f}%" for rule in ("score", "latent", "joint", "oracle")}
    shape = {rule: f"{100 * rules[rule]['shape']['mean']['acc']:.1f}%" for rule in ("score", "joint")}
    return (f"| {label} | {summary['targets']} | {acc['score']} | {acc['latent']} | **{acc['joint']}** | "
            f"{acc['oracle']} | {shape['score']} | {shape['joint']} | {rules['joint']['mean']['auc']:.3f} | "
            f"{summary['seconds_per_target']:.2f} | {per_object} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    args = p.parse_args()
    print("| data | targets | ACC-0.1 score | latent | joint | oracle | score, up to shape symmetry | "
          "joint, up to shape symmetry | AUC joint | s/target | per object, by joint (id:%) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for item in args.runs:
        label, _, folder = item.partition("=")
        print(row(label, json.loads((Path(folder) / "summary.json").read_text())))


if __name__ == "__main__":
    main()
