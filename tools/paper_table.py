#!/usr/bin/env python3
"""The LENS paper's Recall@K table from its real Speck2f output, with lensd's metrics.

    python tools/paper_table.py [--data ../shared/data/lens-figure3] [--run indoor|outdoor] [--tolerance 2]

Reads ``<run>/similarity_matrix.npy`` and ``removed_indexes.txt`` (the original's hand
alignment: after dropping those rows, query q is place q), and prints Recall@K at K = 1, 5,
10, 15, 20, 25 by the paper's convention (``--gt-mode paper``: hard ground truth the
identity, the ±tolerance band soft and set to the matrix minimum first) and by lensd's own
reading (any place within the tolerance counts), beside the paper's table where the run has
one (``SADvLENS_indoor.csv``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lensd.core import metrics  # noqa: E402

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "lens-figure3"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT)
    ap.add_argument("--run", default="indoor")
    ap.add_argument("--tolerance", type=int, default=2)
    a = ap.parse_args(argv)
    d = a.data / a.run
    if not (d / "similarity_matrix.npy").is_file():
        print(f"no {d / 'similarity_matrix.npy'}", file=sys.stderr)
        return 1
    s = np.delete(np.load(d / "similarity_matrix.npy"), json.loads((d / "removed_indexes.txt").read_text()), axis=0)
    hard = np.eye(*s.shape, dtype=bool)
    soft = metrics.tolerance_truth(hard, a.tolerance)
    paper = metrics.evaluate(s, soft, hard=hard).recall
    own = metrics.evaluate(s, soft).recall
    table = {}
    csv = next(d.glob("SADvLENS_*.csv"), None)
    if csv is not None:
        table = {int(r.split(",")[0]): float(r.split(",")[2]) for r in csv.read_text().split()[1:]}
    print(f"{a.run}: {s.shape[0]} queries x {s.shape[1]} places, tolerance ±{a.tolerance}")
    print("| K | paper's table | lensd --gt-mode paper | lensd (tolerance) |")
    print("| --- | --- | --- | --- |")
    for k in metrics.RECALL_NS:
        print(f"| {k} | {table.get(k, '-')} | {paper[k]:.3f} | {own[k]:.3f} |")
    if table:
        same = all(round(paper[k], 2) == v for k, v in table.items())
        print("the paper's table, exactly (to its 2 decimals)" if same else "DIFFERS from the paper's table")
        return 0 if same else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
