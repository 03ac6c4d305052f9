#!/usr/bin/env python3
"""Two designs for "a map kind that wins on every route", measured on the accuracy benchmark's routes.

    nice -n 10 python tools/bench_fusion.py [--seeds 0,1,2] [--seconds 100] [--json]

Both combine the single-bin scores of pipelines lensd has (the template map on the chip, SAD
on the host's frames of the same bins, the STDP map), each fed to the paced matcher:

- **fused**: the template map's and SAD's single-bin scores, each standardised per bin
  (``lensd.core.matching.standardise_rows``), summed with equal weights, standardised again;
- **chosen by smoothness**: every candidate's own estimates, and at each bin the estimate of
  the candidate whose estimates so far moved forward by 0-3 places most often (a label-free
  sign of a right answer on a repeat; ties go to the template map), candidates
  {template, SAD} and {template, SAD, stdp};
- **chosen by evidence**: every candidate's paced matcher, and at each bin the estimate of
  the candidate that predicted the bins best — a fixed-share posterior over candidates
  (switch rate ``1 - DECAY``, as the paced matcher's) from each candidate's predictive
  likelihood, that of a diagonal and a flexible pace filter (:class:`PaceFilter`) mixed by
  the candidate's own posterior. The filters read each candidate's scores turned into normal
  scores by rank (so a candidate whose rows have a few high peaks, the STDP map's, is not
  believed for its tails), with ``mu`` the running median of that normal score at the
  candidate's answers; candidates {template, SAD} and {template, stdp}.

Per route profile (``bench_accuracy.PROFILES``, means over the seeds) and L = 1 ... 30:
Recall@1 of the default (template + paced), of each design, and of the best of the
benchmark's alternatives ({template, stdp, SAD} x {diagonal, flexible}); then each design's
worst gap to that best. Routes, maps and ground truth are bench_accuracy's (cached the same
way). Figures: docs/accuracy.md, "Map kind".
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "tools"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import bench_accuracy as bench  # noqa: E402

LENGTHS = (1, 2, 4, 8, 10, 15, 30)


def route_scores(profile: str, seed: int, seconds: float) -> dict:
    """Per method: single-bin scores, activity, gate; and the strict +-2 truth."""
    from lensd.core import matching, metrics
    from lensd.maps import pipeline

    route = bench.synthetic_route(seed, profile, seconds)
    ref, query = route["ref"].astype(float), route["query"].astype(float)
    out = {"truth": metrics.tolerance_truth(route["gt"], 2, "strict")}
    for method in ("template", "stdp"):
        m = bench.build_map(method, ref, False, seed)
        resp = pipeline.responses(m, query, "chip")
        gate, usable = matching.activity_gate(m.calibration.get("place_activity"))
        out[method] = dict(single=pipeline.scores(m, resp, "chip"), act=resp.sum(1), gate=gate, usable=usable)
    gate, usable = matching.activity_gate(ref.sum(1))
    out["SAD"] = dict(single=matching.standardise_rows(-matching.sad_distance(query, ref)), act=query.sum(1),
                      gate=gate, usable=usable)
    return out


def estimates(d: dict, kind: str, L: int) -> np.ndarray:
    from lensd.core import matching
    from lensd.maps import pipeline

    n = d["single"].shape[1]
    make = {"diagonal": lambda: matching.OnlineMatcher(n, L),
            "flexible": lambda: matching.FlexibleMatcher(n, L, gate=d["gate"], usable=d["usable"]),
            "paced": lambda: matching.PacedMatcher(n, L, gate=d["gate"], usable=d["usable"])}[kind]
    return pipeline.sequence_scores(d["single"], L, make(), d["act"]).argmax(1)


def smooth_choice(cands: list[np.ndarray]) -> np.ndarray:
    """Per bin, the estimate of the candidate with the most 0..3-place forward steps so far."""
    good = [np.concatenate([[0.0], np.cumsum((np.diff(e) >= 0) & (np.diff(e) <= 3))]) for e in cands]
    g = np.stack(good)  # (candidates, bins)
    best = np.argmax(g - 1e-9 * np.arange(len(cands))[:, None], axis=0)  # ties: the first (the default)
    return np.stack(cands)[best, np.arange(g.shape[1])]


@functools.lru_cache(maxsize=None)
def _normal_quantiles(n: int) -> np.ndarray:
    from statistics import NormalDist

    return np.array([NormalDist().inv_cdf((k + 1) / (n + 1)) for k in range(n)])


def _normal_scores(row: np.ndarray) -> np.ndarray:
    """The row's ranks as standard normal quantiles: the same distribution for any source."""
    out = np.empty(len(row))
    out[np.argsort(row, kind="stable")] = _normal_quantiles(len(row))
    return out


def evidence_choice(ds: list[dict], L: int) -> np.ndarray:
    """Per bin, the estimate of the candidate whose pace filters predicted the bins best."""
    from lensd.core import matching

    class Candidate:
        def __init__(self, d):
            self.d = d
            self.m = matching.PacedMatcher(d["single"].shape[1], L, gate=d["gate"], usable=d["usable"])
            eps = 1.0 / len(self.m._cols)
            self.fd, self.ff = matching.PaceFilter(len(self.m._cols), eps), matching.PaceFilter(len(self.m._cols), eps)
            self.w, self.mus = 0.5, []

        def push(self, i):
            m, s = self.m, self.d["single"][i]
            p_flex, held = m.flexible.speed.probabilities(), m.flexible.held
            seq = m.push_scores(s, self.d["act"][i])
            if m.flexible.held > held:  # a stop: no evidence either way
                return int(np.argmax(seq)), None
            r = _normal_scores(np.asarray(s, float)[m._cols])
            mu = max(float(np.median(self.mus[-matching.MU_WINDOW:])), 0.25) if len(self.mus) >= matching.MU_MIN else 1.0
            ld, lf = self.fd.update(r, np.array([0.0, 1.0]), mu), self.ff.update(r, p_flex, mu)
            self.w, ev = matching.fixed_share_step(self.w, lf, ld, m.switch)
            j = int(np.argmax(seq[m._cols]))
            self.mus.append(float(r[j]))
            return int(m._cols[j]), ev

    cands = [Candidate(d) for d in ds]
    k = len(cands)
    post, out = np.full(k, 1.0 / k), []
    switch = 1.0 - matching.DECAY
    for i in range(len(ds[0]["single"])):
        got = [c.push(i) for c in cands]
        post = (1 - switch) * post + switch / k
        if all(ev is not None for _, ev in got):
            lp = np.log(post) + np.array([ev for _, ev in got])
            post = np.exp(lp - lp.max())
            post /= post.sum()
        out.append(got[int(np.argmax(post))][0])  # ties: the first (the template map)
    return np.array(out)


def main(argv=None) -> int:
    from lensd.core import matching

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--seconds", type=float, default=100.0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    designs = ("default", "fused", "smooth2", "smooth3", "evidence-SAD", "evidence-stdp", "best alternative")
    table: dict = {}
    for profile in bench.PROFILES:
        acc = {k: {L: [] for L in LENGTHS} for k in designs}
        for seed in seeds:
            d = route_scores(profile, seed, a.seconds)
            t = d["truth"]
            fused = dict(d["template"], single=matching.standardise_rows(
                matching.standardise_rows(d["template"]["single"]) + matching.standardise_rows(d["SAD"]["single"])))
            for L in LENGTHS:
                if L > len(t) // 2:
                    continue
                rows = np.arange(L - 1, len(t))

                def r1(est):
                    return float(np.mean(t[rows, est[rows]]))

                paced = {m: estimates(d[m], "paced", L) for m in ("template", "SAD", "stdp")}
                acc["default"][L].append(r1(paced["template"]))
                acc["fused"][L].append(r1(estimates(fused, "paced", L)))
                acc["smooth2"][L].append(r1(smooth_choice([paced["template"], paced["SAD"]])))
                acc["smooth3"][L].append(r1(smooth_choice([paced["template"], paced["SAD"], paced["stdp"]])))
                acc["evidence-SAD"][L].append(r1(evidence_choice([d["template"], d["SAD"]], L)))
                acc["evidence-stdp"][L].append(r1(evidence_choice([d["template"], d["stdp"]], L)))
                acc["best alternative"][L].append(max(r1(estimates(d[m], k, L)) for m in ("template", "stdp", "SAD")
                                                      for k in ("diagonal", "flexible")))
        table[profile] = {k: {L: float(np.mean(v)) for L, v in acc[k].items() if v} for k in designs}
        row = table[profile]
        print(f"{profile} ({len(seeds)} seeds, {a.seconds:g} s)", flush=True)
        for k in designs:
            print(f"  {k:17s} " + " ".join(f"L={L}:{v:.3f}" for L, v in row[k].items()), flush=True)
    print("worst gap to the best alternative:")
    for k in designs[:-1]:
        gaps = [(table[p][k][L] - table[p]["best alternative"][L], p, L) for p in table for L in table[p][k]]
        g, prof, L = min(gaps)
        print(f"  {k:17s} {g:+.3f} ({prof}, L = {L})")
    if a.json:
        print(json.dumps(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
