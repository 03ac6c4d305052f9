#!/usr/bin/env python3
"""How much of a bin's event level the template map's place scores should keep, measured.

    nice -n 10 python tools/bench_level.py [--seeds 0,1,2] [--seconds 100] [--profiles ...]

On dense, flat frames (the synthetic street) a distance that keeps the level (SAD's L1) is
ahead of the template map's correlation at L = 1 on a repeat at the teach pace, and behind it
on the sequences of a repeat whose pace varies. This prints, per route profile (means over
the seeds), Recall@1 at L = 1 ... 30 with the paced matcher, float numerics of the template
chain (``lensd.core.models``), for:

- ``template``: the default map's scores (z-scored template plus its level part);
- ``knee-L1``: an L1-like distance the chip could compute from the knee layer it already
  has: the squared distance between the ramps ``min(x, 0.5m)``, ``[0.5m, m]``, ``[m, 2m]``,
  ``> 2m`` of each pixel (``m``: the frame mean; the differences of the knee neurons), each
  ramp over its width, so the sum approximates ``|q - r|`` — SAD relative to the mean;
- ``gain-true``: the level part with the host's per-place offset ``lambda k ||r||^2`` scaled by
  the query's true gain ``k`` (its level over the true place's, from the ground truth), which
  turns the level part into ``-lambda k ||q / k - r||^2``: what the level could add if the
  gain were known (``x2``: with twice the level weight);
- ``gain-online``: the same with ``k`` estimated causally, the median over the last five bins
  of the query's level over the level of the place the matcher answered.

and the correlation between the true gain and the query's true pace (places per bin): how
far events per bin follow speed on these routes. Routes and ground truth are
``bench_accuracy``'s (cached the same way). Figures: docs/accuracy.md, "Map kind".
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

import bench_accuracy as bench  # noqa: E402

LENGTHS = (1, 2, 4, 8, 10, 15, 30)
VARIANTS = ("template", "knee-L1", "gain-true", "gain-true x2", "gain-online")


def route_parts(profile: str, seed: int, seconds: float) -> dict:
    """The template chain's float parts for one route: correlation and level terms apart."""
    from lensd.core import matching, metrics, models

    route = bench.synthetic_route(seed, profile, seconds)
    ref, query = route["ref"].astype(float), route["query"].astype(float)
    net = models.train_template(ref)
    s = net.params["strength"]
    gr, gq = models.features(s, ref), models.features(s, query)
    gt = np.asarray(route["gt"])
    true_place = gt.argmax(axis=1) if gt.ndim == 2 else gt
    gate, usable = matching.activity_gate(ref.sum(axis=1))
    return dict(corr=gq @ models.templates(gr).T, lin=2.0 * gq @ gr.T, off=(gr * gr).sum(axis=1),
                lam=float(net.params.get("level_scale", 0.0)), ref=ref, query=query, true_place=true_place,
                q_level=gq.mean(axis=1), r_level=gr.mean(axis=1), act=query.sum(axis=1), gate=gate, usable=usable,
                truth=metrics.tolerance_truth(gt, 2, "strict"))


def knee_ramps(x: np.ndarray) -> np.ndarray:
    """Each pixel's ramps between the template chain's knees (0 and ``models.KNEE_CS`` frame
    means): the differences of its knee-layer neurons (``models.knee_weights``), each over the
    square root of its width (the last over the top knee's), so that squared distances
    approximate the L1 distance."""
    from lensd.core import models

    n = x.shape[1]
    k = np.maximum(x @ models.knee_weights(n).T, 0.0).reshape(len(x), len(models.KNEE_CS) + 1, n)
    m = np.maximum(x.mean(axis=1), 1e-9)[:, None]
    edges = (0.0, *models.KNEE_CS)
    widths = [b - a for a, b in zip(edges, edges[1:])] + [edges[-1]]
    ramps = [k[:, j] - k[:, j + 1] for j in range(len(edges) - 1)] + [k[:, -1]]
    return np.concatenate([r / np.sqrt(w * m) for r, w in zip(ramps, widths)], axis=1)


def recall(d: dict, rows, L: int) -> float:
    """Recall@1 of the paced matcher fed ``rows(t, answers so far)`` bin by bin."""
    from lensd.core import matching, metrics

    mt = matching.PacedMatcher(d["corr"].shape[1], L, gate=d["gate"], usable=d["usable"])
    seqs, answers = [], []
    for t in range(len(d["corr"])):
        seq = mt.push_scores(rows(t, answers), d["act"][t])
        seqs.append(seq)
        answers.append(mt.decide(seq).place)
    return float(metrics.evaluate(np.stack(seqs)[L - 1:], d["truth"][L - 1:], ns=(1,)).recall[1])


def variant_rows(d: dict, name: str):
    from lensd.core import matching

    z = matching.standardise_rows

    def level_row(t: int, k: float, mult: float = 1.0) -> np.ndarray:
        lam = d["lam"] * mult
        return z((d["corr"][t] + lam * (d["lin"][t] - k * d["off"]))[None])[0]

    if name == "template":
        return lambda t, a: level_row(t, 1.0)
    if name == "knee-L1":
        qr, rr = knee_ramps(d["query"]), knee_ramps(d["ref"])
        single = z(-(((qr[:, None, :] - rr[None, :, :]) ** 2).sum(axis=2)))
        return lambda t, a: single[t]
    true_gain = d["q_level"] / np.maximum(d["r_level"][d["true_place"]], 1e-9)
    if name.startswith("gain-true"):
        mult = 2.0 if name.endswith("x2") else 1.0
        return lambda t, a: level_row(t, float(true_gain[t]), mult)
    if name == "gain-online":
        def rows(t: int, answers: list[int]) -> np.ndarray:
            ratios = [d["q_level"][u] / max(d["r_level"][p], 1e-9) for u, p in enumerate(answers)][-5:]
            return level_row(t, float(np.median(ratios)) if ratios else 1.0)
        return rows
    raise ValueError(name)


def gain_pace_correlation(d: dict) -> float:
    gain = d["q_level"] / np.maximum(d["r_level"][d["true_place"]], 1e-9)
    pace = np.convolve(np.gradient(d["true_place"].astype(float)), np.ones(3) / 3, mode="same")
    ok = pace > 0.05
    return float(np.corrcoef(np.log(gain[ok]), np.log(pace[ok]))[0, 1]) if ok.sum() > 2 and pace[ok].std() > 0 else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--seconds", type=float, default=100.0)
    ap.add_argument("--profiles", default="steady,random,stop-and-go,speed-change")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"Recall@1, paced matcher, float template chain, {args.seconds:g} s routes, seeds {args.seeds}; "
          f"L = {' / '.join(map(str, LENGTHS))}")
    for profile in args.profiles.split(","):
        parts = [route_parts(profile, s, args.seconds) for s in seeds]
        corr = np.nanmean([gain_pace_correlation(d) for d in parts])
        print(f"{profile}: correlation of log true gain with log true pace {corr:+.2f}")
        for name in VARIANTS:
            rows = [variant_rows(d, name) for d in parts]  # once per route, every L reads them
            r = [np.mean([recall(d, f, L) for d, f in zip(parts, rows)]) for L in LENGTHS]
            print(f"  {name:13s} " + " ".join(f"{v:.3f}" for v in r), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
