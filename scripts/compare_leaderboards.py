"""Two leaderboards of the same models side by side: IS_5->15 / IS_5->30 / Acc / MAR 5->30.

    python scripts/compare_leaderboards.py --before A.csv [A2.csv ...] --after B.csv \
        [--before-label shipped] [--after-label re-scored]

``--before`` may name several CSVs; a model's row comes from the last one that has it (so a
model re-shipped later overrides the earlier run). Prints a Markdown table with the difference
of IS_5->30 (after - before).
"""
from __future__ import annotations

import argparse
import csv
import sys


def rows(paths: list[str]) -> dict[str, dict]:
    out = {}
    for p in paths:
        with open(p) as f:
            for r in csv.DictReader(f):
                out[r["model"]] = r
    return out


def cell(r: dict | None) -> str:
    if r is None:
        return "-"
    mar = r.get("MAR_5->30")
    return (f"{float(r['IS_5->15']):.2f} / {float(r['IS_5->30']):.2f} / {float(r['Acc']):.3f}"
            + (f" / {float(mar):.3f}" if mar not in (None, "") else ""))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", nargs="+", required=True)
    p.add_argument("--after", required=True)
    p.add_argument("--before-label", default="before")
    p.add_argument("--after-label", default="after")
    args = p.parse_args(argv)
    before, after = rows(args.before), rows([args.after])
    print(f"| model | {args.before_label} | {args.after_label} | IS_5->30 change |")
    print("|---|---|---|---:|")
    for model, r in after.items():
        b = before.get(model)
        change = f"{float(r['IS_5->30']) - float(b['IS_5->30']):+.2f}" if b else "-"
        print(f"| {model} | {cell(b)} | {cell(r)} | {change} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
