#!/usr/bin/env python3
"""``lensd map choose`` out of sample: choose on the first half of a repeat, score the second.

    LENSD_CACHE_DIR=... nice -n 10 python tools/bench_choose.py [--seconds 100] [--seeds 0,1,2]

Per synthetic route (``bench_accuracy``'s routes, cached the same way) and sequence length,
the six pipelines ``map choose`` compares (template and STDP maps, each with the paced,
flexible and diagonal matchers, chip numerics) run over the whole repeat; the choice is made
on the first half of its queries and every figure printed is Recall@1 on the second half:
the default (template + paced), the choice by ``map choose``'s rule
(:func:`lensd.maps.evaluate.best_pipeline`: the default unless beaten beyond chance), the
choice by the highest Recall@1 alone, and the best of the five alternatives (known only
afterwards). Means over the seeds. Figures: docs/accuracy.md, "Choosing on your own route".
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "tools"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import bench_fusion  # noqa: E402

from lensd.core import matching  # noqa: E402
from lensd.maps.evaluate import best_pipeline  # noqa: E402

LENGTHS = (1, 2, 4, 8, 10, 15, 30)
PROFILES = ("random", "steady", "stop-and-go", "speed-change", "steady-hard", "legged", "changed")
ORDER = (("template", "paced"), ("template", "flexible"), ("template", "diagonal"),
         ("stdp", "diagonal"), ("stdp", "paced"), ("stdp", "flexible"))


def correct(d: dict, method: str, kind: str, L: int) -> np.ndarray:
    """Per query from L - 1 on with a true place: whether the pipeline's answer was right."""
    s = d[method]
    n = s["single"].shape[1]
    mt = {"diagonal": lambda: matching.OnlineMatcher(n, L),
          "flexible": lambda: matching.FlexibleMatcher(n, L, gate=s["gate"], usable=s["usable"]),
          "paced": lambda: matching.PacedMatcher(n, L, gate=s["gate"], usable=s["usable"])}[kind]()
    seq = mt.score_matrix(s["single"], s["act"])[L - 1:]
    truth = d["truth"][L - 1:]
    has = truth.any(axis=1)
    return truth[np.arange(len(seq)), seq.argmax(axis=1)][has].astype(float)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=100.0)
    p.add_argument("--seeds", default="0,1,2")
    a = p.parse_args(argv)
    seeds = [int(x) for x in a.seeds.split(",")]
    print(f"Recall@1 on the second half of each repeat, L = {', '.join(map(str, LENGTHS))}; "
          f"{a.seconds:g} s routes, seeds {a.seeds}", flush=True)
    worst = {"rule": 0.0, "argmax": 0.0}
    for profile in PROFILES:
        rows = {k: [] for k in ("default", "map choose", "highest R@1", "best alternative")}
        for seed in seeds:
            d = bench_fusion.route_scores(profile, seed, a.seconds)
            got = {k: [] for k in rows}
            for L in LENGTHS:
                if L > len(d["truth"]) // 2:
                    continue
                c = {o: correct(d, *o, L) for o in ORDER}
                h = len(c[ORDER[0]]) // 2
                first = [{"recall_at_1": float(v[:h].mean()), "correct": list(v[:h] > 0)} for v in c.values()]
                second = [float(v[h:].mean()) for v in c.values()]
                got["default"].append(second[0])
                got["map choose"].append(second[best_pipeline(first, L)])
                got["highest R@1"].append(second[int(np.argmax([r["recall_at_1"] for r in first]))])
                got["best alternative"].append(max(second[1:]))
            for k in rows:
                rows[k].append(got[k])
        print(profile, flush=True)
        means = {k: np.mean(v, axis=0) for k, v in rows.items()}
        for k, v in means.items():
            print(f"  {k:17s}" + " ".join(f"{x:.3f}" for x in v), flush=True)
        worst["rule"] = min(worst["rule"], float((means["map choose"] - means["default"]).min()))
        worst["argmax"] = min(worst["argmax"], float((means["highest R@1"] - means["default"]).min()))
    print(f"worst cell against the default: map choose {worst['rule']:+.3f}, highest R@1 {worst['argmax']:+.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
