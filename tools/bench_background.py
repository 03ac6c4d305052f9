#!/usr/bin/env python3
"""The paced matcher's place background and the variants of it that were measured and dropped.

    nice -n 10 python tools/bench_background.py [--seeds 0,1,2] [--seconds 100] [--routes ...]

:class:`lensd.core.matching.PlaceBackground` reads each bin's single-bin scores against every
place's usual score so far: a per-place mean pooled over the map traverse's bins (one per
place, at 0) and the query's driving bins, each bin weighted by the probability that the
robot is not at that place, shrunk by empirical Bayes. Each variant here changes one of
those choices:

- **none**: the paced matcher without it (``background=False``);
- **the default**: as shipped;
- **not shrunk**: the pooled mean as it is;
- **query only**: the mean over the query's bins alone (no map-traverse bins), shrunk;
- **mean and spread**: the pooled mean and spread, each place's score standardised by both
  (not shrunk): the map's static calibration continued in full;
- **unweighted**: every driving bin counts for every place, where the robot is too;
- **forgetting**: a running mean over the query's bins forgotten at the speed prior's rate
  (``1 - DECAY``), no map-traverse bins, unweighted, not shrunk.

Prints Recall@1 at L = 1 ... 30, chip numerics, per route (means over the seeds); routes,
maps and ground truth are ``bench_accuracy``'s (cached the same way), the single-bin scores
``bench_pace_level.route_data``'s. Figures: docs/accuracy.md, "Matcher designs tried and
dropped".
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "tools"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import bench_pace_level as pace_level  # noqa: E402

from lensd.core import matching  # noqa: E402


class NotShrunk(matching.PlaceBackground):
    def offsets(self) -> np.ndarray:
        return self._sum / (self.prior_bins + self.weight) if self.bins >= 2 else np.zeros(self.n_places)


class MeanAndSpread(matching.PlaceBackground):
    def apply(self, scores: np.ndarray) -> np.ndarray:
        total = self.prior_bins + self.weight
        mean = self._sum / total
        var = np.maximum((self.prior_bins + self._sum_sq) / total - mean * mean, 1e-6)
        return matching.standardise_rows((np.asarray(scores, float) - mean) / np.sqrt(var))


class Unweighted(matching.PlaceBackground):
    def update(self, scores: np.ndarray, here: np.ndarray) -> None:
        super().update(scores, np.zeros(self.n_places))


class Forgetting(matching.PlaceBackground):
    def update(self, scores: np.ndarray, here: np.ndarray) -> None:
        rate = max(1.0 / (self.bins + 1), 1.0 - matching.DECAY)
        self._sum = (1.0 - rate) * self._sum + rate * np.asarray(scores, float)  # the running mean itself
        self.bins += 1

    def offsets(self) -> np.ndarray:
        return self._sum.copy()


VARIANTS = {
    "none": None,
    "the default": matching.PlaceBackground,
    "not shrunk": NotShrunk,
    "query only": lambda n: matching.PlaceBackground(n, prior_bins=1e-9),
    "mean and spread": MeanAndSpread,
    "unweighted": Unweighted,
    "forgetting": Forgetting,
}


def matcher(d: dict, L: int, variant: str) -> matching.PacedMatcher:
    n = d["single"].shape[1]
    make = VARIANTS[variant]
    mt = matching.PacedMatcher(n, L, gate=d["gate"], usable=d["usable"], background=make is not None)
    if make is not None and make is not matching.PlaceBackground:
        mt.background = make(n)
    return mt


def main(argv=None) -> int:
    return pace_level.measure({k: functools.partial(matcher, variant=k) for k in VARIANTS}, argv,
                              __doc__.splitlines()[0])


if __name__ == "__main__":
    raise SystemExit(main())
