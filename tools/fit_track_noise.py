#!/usr/bin/env python3
"""Fit the pose track's measurement noise model (lensd.core.track.NOISE_MODEL) on synthetic routes.

    python tools/fit_track_noise.py [--seeds 1 2] [--seconds 180] [--lengths 1 2 4 8 16 30]

For each seed: a synthetic route pair (lensd.synth, the demo route's generator), a map trained
on its mapping traverse exactly as the demo map is (lensd.maps.demo.train_route_map), the query
traverse's frames through the chip numerics, and the online matcher at each sequence length.
Every estimate (warm-up included, as the daemon sees them) gives one sample: its quality
features as the tracker computes them (lensd.core.track.QualityNormaliser: margin and output
spikes relative to their running medians in that run; the bins in the sequence) and whether
it is right (within ``--inlier`` places of the true place). Fitted:

- ``pi``: P(right | features), a logistic regression (Newton's method, numpy only);
- ``sigma``: the rms error, in places, of the right estimates.

Then, with that model, the filter's two remaining choices are swept on the same routes: the
process noise, and how much of a sequence estimate's overlap with its neighbours (L-1 shared
bins) shows in its errors (``overlap``: the covariance counts an estimate's noise
``bins**overlap`` times), chosen by the issue's criterion (the best worst-case Recall@1 gain).
The evaluation routes (Brisbane Event VPR, synthetic seed 0) are not used, so the figures
in the README measure how the model carries over. Prints the NoiseModel to paste into
lensd/track.py, and how well it is calibrated on the fitting data.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _matcher(m, L: int, own: bool):
    """The map's own online matcher (``--own-matcher``) or None: the diagonal one."""
    from lensd.core import matching

    return matching.matcher_for_map(m, length=L) if own else None


def samples(single: np.ndarray, spikes: np.ndarray, truth_place: np.ndarray, lengths, min_spikes: int = 1,
            m=None, own: bool = False):
    """Rows (log margin ratio, log spike ratio, log bins, |error| places) for every estimate."""
    from lensd.core import track
    from lensd.maps import pipeline

    rows = []
    for L in lengths:
        norm = track.QualityNormaliser()
        matches = pipeline.online_matches(single, L, matcher=_matcher(m, L, own), activity=spikes)
        for mt, n, tp in zip(matches, spikes, truth_place):
            if n < min_spikes:
                continue
            mr, sr = norm.ratios(mt.margin, n)
            if tp < 0:
                continue
            rows.append((np.log(max(mr, 1e-3)), np.log(max(sr, 1e-3)), np.log(max(mt.bins, 1)), abs(mt.place - tp)))
    return np.array(rows)


def logistic_fit(X: np.ndarray, y: np.ndarray, ridge: float = 1e-3, iters: int = 50) -> np.ndarray:
    """Weights (bias first) maximising the log-likelihood of y ~ Bernoulli(logistic(X w))."""
    A = np.column_stack([np.ones(len(X)), X])
    w = np.zeros(A.shape[1])
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(A @ w, -30, 30)))
        g = A.T @ (p - y) + ridge * w
        H = (A * (p * (1 - p))[:, None]).T @ A + ridge * np.eye(len(w))
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


def route_data(seed: int, seconds: float):
    """(map, single-bin scores, output spikes per bin, ground truth) of one synthetic route."""
    from lensd.io import synth
    from lensd.maps import demo, pipeline

    pair = synth.generate_route(demo.route_config(seconds, seed))
    m = demo.train_route_map(pair)
    frames = synth.input_frames(pair.query, pair.config)
    resp = pipeline.responses(m, frames.reshape(len(frames), -1).astype(np.float64), "chip")
    single = pipeline.scores(m, resp, "chip")
    return m, single, resp.sum(axis=1), pair.ground_truth


def truth_places(gt: np.ndarray) -> np.ndarray:
    return np.where(gt.any(axis=1), np.argmax(gt, axis=1), -1)


def sweep(routes, model, values, overlaps, lengths=(1, 4, 10, 30), own: bool = False) -> dict[tuple[float, float], tuple]:
    """Per (process noise, overlap exponent): (the worst gain in Recall@1 of the track over
    the raw matcher, the mean gain, the mean fraction of tracked queries whose true place lies
    within 2 sigma) over the routes and lengths, tolerance 3."""
    from dataclasses import replace

    from lensd.core import track
    from lensd.maps import pipeline

    out = {}
    for q in values:
        for g in overlaps:
            st = track.TrackSettings(process_noise=q, measurement_noise=model.sigma)
            nm = replace(model, overlap=g)
            ev = [pipeline.evaluate_track(m, single, spk, gt, L, settings=st, noise_model=nm,
                                          matcher=_matcher(m, L, own), activity=spk)
                  for m, single, spk, gt in routes for L in lengths]
            gain = [e["track"]["recall_at_1"] - e["raw"]["recall_at_1"] for e in ev]
            cover = [e["track"]["tracked"]["within_2_sigma"] or 0.0 for e in ev]
            out[(q, g)] = (float(np.min(gain)), float(np.mean(gain)), float(np.mean(cover)))
    return out


def choose(results: dict):
    """The issue's criterion: the track must not lower Recall@1 anywhere — the best worst
    gain over the routes and lengths, ties by the mean gain. (The 2-sigma coverage is
    printed beside: no setting reached 0.9 on the fitting routes, see the README.)"""
    return max(results, key=lambda k: (results[k][0], results[k][1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--seconds", type=float, default=180.0)
    ap.add_argument("--lengths", type=int, nargs="+", default=[1, 2, 4, 8, 16, 30])
    ap.add_argument("--inlier", type=float, default=3.0, help="an estimate within this many places is right")
    ap.add_argument("--process-noise", type=float, nargs="+", default=[0.02, 0.05, 0.1, 0.2, 0.5])
    ap.add_argument("--overlap", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75, 1.0])
    ap.add_argument("--own-matcher", action="store_true",
                    help="fit on the map's own matcher's answers (the paced one for template maps), not the diagonal one's")
    a = ap.parse_args(argv)
    from lensd.core import track

    routes = [route_data(s, a.seconds) for s in a.seeds]
    data = np.vstack([samples(single, spk, truth_places(gt), a.lengths, m=m, own=a.own_matcher)
                      for m, single, spk, gt in routes])
    X, err = data[:, :3], data[:, 3]
    y = (err <= a.inlier).astype(np.float64)
    w = logistic_fit(X, y)
    sigma = float(np.sqrt(np.mean(err[y > 0] ** 2)))
    p = 1.0 / (1.0 + np.exp(-(np.column_stack([np.ones(len(X)), X]) @ w)))
    print(f"{len(y)} estimates from seeds {a.seeds} ({a.seconds:.0f} s routes), L = {a.lengths}; "
          f"right (|error| <= {a.inlier:g} places): {y.mean():.3f}")
    print("calibration (predicted P(right) decile -> observed):")
    edges = np.quantile(p, np.linspace(0, 1, 6))
    for lo, hi in zip(edges[:-1], edges[1:]):
        s = (p >= lo) & (p <= hi)
        print(f"  {lo:.2f}-{hi:.2f}: predicted {p[s].mean():.3f}, observed {y[s].mean():.3f} ({s.sum()})")
    seeds = " and ".join(map(str, a.seeds))
    model = track.NoiseModel(float(w[0]), float(w[1]), float(w[2]), float(w[3]), sigma, a.inlier)
    res = sweep(routes, model, a.process_noise, a.overlap, own=a.own_matcher)
    print("process noise (places/s^2), overlap -> Recall@1 gain of the track over the raw matcher "
          "(seeds x L = 1, 4, 10, 30), truth within 2 sigma:")
    for (q, g), (lo, mean, cover) in res.items():
        print(f"  {q:6.3f} {g:4.2f}: worst {lo:+.4f}, mean {mean:+.4f}, within 2 sigma {cover:.3f}")
    q, g = choose(res)
    print(f"chosen: process_noise {q:g}, overlap {g:g}")
    print(f'NOISE_MODEL = NoiseModel(bias={w[0]:.3f}, w_margin={w[1]:.3f}, w_spikes={w[2]:.3f}, '
          f'w_length={w[3]:.3f}, sigma={sigma:.3f}, inlier_places={a.inlier:g}, overlap={g:g},\n'
          f'                         fitted_on="synthetic seeds {seeds}, {a.seconds:.0f} s, L {",".join(map(str, a.lengths))}")')
    return 0


if __name__ == "__main__":
    sys.exit(main())
