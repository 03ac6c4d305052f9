#!/usr/bin/env python3
"""The bin's level in the paced matcher's diagonal hypothesis, measured (a design not kept).

    nice -n 10 python tools/bench_pace_level.py [--seeds 0,1,2] [--seconds 100] [--routes ...]

At the teach pace a place's level repeats: the place layer's spike total of a query bin is
close to that of its place in the map traverse (``calibration.place_activity``), and the
level differs between places (on the synthetic steady routes the log level of the map's
places spreads 0.48, the query's residual at its true place 0.13). Where the pace varies the
level follows the speed instead (docs/accuracy.md, "Map kind"). This variant of
:class:`lensd.core.matching.PacedMatcher` therefore gives the level to the diagonal
hypothesis only: its single-bin scores become ``standardise(s + w * l)`` with
``l = standardise(-|x - a_r - b|)`` (``x``: the bin's log level, ``a_r``: place ``r``'s,
``b``: the median residual at the flexible matcher's answers over the last ``MU_WINDOW``
bins) and ``w = mu_l / mu`` (the level's and the shape's mean z-score at those answers: the
naive-Bayes weight of two standardised sources). The choice between the hypotheses stays on
the shape scores alone, so the level changes only the diagonal's answers. ``paced + SAD``
puts SAD's standardised scores on the host's frames of the same bins in place of ``l`` (the
most a second, level-keeping neuron per place on the chip could carry). Prints Recall@1 at
L = 1 ... 30, chip numerics, the paced matcher with and without them, per route (means
over the seeds); routes and ground truth are ``bench_accuracy``'s (cached the same way).
Figures: docs/accuracy.md, "Matcher designs tried and dropped".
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

from lensd.core import matching  # noqa: E402

LENGTHS = (1, 2, 4, 8, 10, 15, 30)


class LevelPaced(matching.PacedMatcher):
    """The paced matcher with the bin's level in its diagonal hypothesis (module docstring)."""

    def __init__(self, n_places: int, length: int, *, place_activity: np.ndarray, sad: np.ndarray | None = None,
                 **kw):
        super().__init__(n_places, length, **kw)
        self.level = np.log(np.maximum(np.asarray(place_activity, float), 1.0))[self._cols]
        self.sad = sad  # (Q, places): SAD's scores per query bin, used in place of the level

    def reset(self) -> None:
        super().reset()
        self._resid: list[float] = []  # query level - answered place's level
        self._mu_level: list[float] = []  # the level's z-score at the answer
        self._bin = 0  # bins pushed, held ones too (the row of ``sad``)

    def _level_z(self, x: float, b: float) -> np.ndarray:
        if self.sad is not None:
            return matching.standardise_rows(self.sad[self._bin - 1][self._cols])
        return matching.standardise_rows(-np.abs(x - self.level - b))

    def push_scores(self, scores: np.ndarray, activity: float | None = None) -> np.ndarray:
        self._bin += 1
        return super().push_scores(scores, activity)

    def _diagonal_scores(self, sc: np.ndarray, activity: float | None, flexible: np.ndarray) -> np.ndarray:
        x = float(np.log(max(float(activity if activity is not None else 1.0), 1.0)))
        out = sc
        if len(self._resid) >= matching.MU_MIN:  # the weights from the bins before this one
            b = float(np.median(self._resid[-matching.MU_WINDOW:]))
            w = max(float(np.median(self._mu_level[-matching.MU_WINDOW:])), 0.0) / self.flexible.speed.mu
            out = matching.standardise_rows(sc + w * self._level_z(x, b))
        j = int(np.argmax(flexible[self._cols]))  # the flexible's answer: not chosen by the level
        self._resid.append(x - float(self.level[j]))
        b = float(np.median(self._resid[-matching.MU_WINDOW:]))
        self._mu_level.append(float(self._level_z(x, b)[j]))
        for hist in (self._resid, self._mu_level):
            if len(hist) > 2 * matching.MU_WINDOW:
                del hist[:-matching.MU_WINDOW]
        return out


def route_data(route: str, seed: int, seconds: float, data: Path) -> dict:
    from lensd.core import metrics
    from lensd.maps import pipeline

    if route.startswith("brisbane"):
        r, tol, bris = bench.brisbane(data, route.endswith("reverse")), 3, True
    else:
        r, tol, bris = bench.synthetic_route(seed, route.removeprefix("synth-"), seconds), 2, False
    ref, query = r["ref"].astype(float), r["query"].astype(float)
    m = bench.build_map("template", ref, bris)
    resp = pipeline.responses(m, query, "chip")
    act = np.asarray(m.calibration["place_activity"], float)
    gate, usable = matching.activity_gate(act)
    return dict(single=pipeline.scores(m, resp, "chip"), act=resp.sum(1), place_activity=act, gate=gate,
                usable=usable, truth=metrics.tolerance_truth(r["gt"], tol, "strict"),
                sad=matching.standardise_rows(-matching.sad_distance(query, ref)))


def recall(d: dict, matcher, L: int) -> float:
    """Recall@1 as bench_accuracy counts it (warm-up rows out, queries with no true place out)."""
    from lensd.maps import pipeline

    ev = pipeline.evaluate_sequence(d["single"], d["truth"], L, matcher, ns=(1,), activity=d["act"])[0]
    return float(ev.recall[1])


def measure(matchers: dict, argv=None, description: str = "") -> int:
    """Recall@1 of each of ``matchers`` (name -> ``make(d, L)``, a fresh matcher for route data
    ``d`` and sequence length ``L``) on the routes the command line names, per route (means
    over the seeds), printed; shared with tools/bench_background.py."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--seconds", type=float, default=100.0)
    p.add_argument("--routes", default=",".join(bench.ROUTES))
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    a = p.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    for route in a.routes.split(","):
        if route.startswith("brisbane") and not (a.data / "brisbane-event-vpr").is_dir():
            print(f"{route}: skipped, no Brisbane data under {a.data}")
            continue
        rows: dict = {name: [] for name in matchers}
        for seed in seeds[:1] if route.startswith("brisbane") else seeds:
            d = route_data(route, seed, a.seconds, a.data)
            Ls = [L for L in LENGTHS if L <= len(d["single"]) // 2 or route.startswith("brisbane")]
            for name, make in matchers.items():
                rows[name].append([recall(d, make(d, L), L) for L in Ls])
        print(f"{route} (L = {', '.join(map(str, Ls))})", flush=True)
        width = max(map(len, matchers))
        for name, v in rows.items():
            print(f"  {name:{width}s} " + " ".join(f"{x:.3f}" for x in np.mean(v, 0)), flush=True)
    return 0


def _level(d: dict, L: int, sad: bool) -> LevelPaced:
    return LevelPaced(d["single"].shape[1], L, gate=d["gate"], usable=d["usable"],
                      place_activity=d["place_activity"], sad=d["sad"] if sad else None)


def main(argv=None) -> int:
    return measure({
        "paced": lambda d, L: matching.PacedMatcher(d["single"].shape[1], L, gate=d["gate"], usable=d["usable"]),
        "paced + level": lambda d, L: _level(d, L, False),
        "paced + SAD": lambda d, L: _level(d, L, True),
    }, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    raise SystemExit(main())
