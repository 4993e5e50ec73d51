"""Merge the results.json of two ``ufm-coreg evaluate`` runs over the same pairs into one table.

    python benchmarks/merge_eval.py OUT_UFM/results.json OUT_BASE/results.json MERGED   # MERGED.json, MERGED.md

The matchers of the first run replace the same matchers of the second. The runs must cover the same (set, category, pair) keys (same --set, --limit, --seed, --categories).
"""
from __future__ import annotations

import json
import sys

from ufm_coreg.eval.report import markdown_table


def main(argv=None) -> int:
    a, b, out = (sys.argv[1:] if argv is None else argv)
    A, B = json.load(open(a)), json.load(open(b))
    keys = [{(p["set"], p["category"], p["id"]) for p in R["pairs"]} for R in (A, B)]
    if keys[0] != keys[1]:
        print(f"the runs cover different pairs ({len(keys[0] ^ keys[1])} differ): use the same --set/--limit/--seed",
              file=sys.stderr)
        return 2
    # the first run's matchers replace the second's (its pairs and its summary rows)
    mine = {p["matcher"] for p in A["pairs"]}
    merged = dict(B, summary={**{k: v for k, v in B["summary"].items() if k not in mine}, **A["summary"]},
                  pairs=[p for p in B["pairs"] if p["matcher"] not in mine] + A["pairs"])
    with open(out + ".json", "w") as fh:
        json.dump(merged, fh, indent=1)
    table = markdown_table(merged)
    with open(out + ".md", "w") as fh:
        fh.write(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
