"""Atlases: a route longer than one chip as overlapping segment maps (pure: no I/O).

:func:`plan_segments` cuts ``n`` places into segments of at most ``segment_places`` that
overlap by ``overlap``; :func:`build_atlas` trains one map per segment with the caller's
map maker on that segment's rows of the reference counts, the places keeping their names
and positions (segment place j is atlas place ``first + j``). :class:`SeamPilot` decides,
from an atlas-wide along-route position, which segment should be on the chip (the seam is
the middle of each overlap; a hysteresis keeps a robot standing on a seam from swapping
back and forth), and which neighbour to prepare ahead.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from lensd.io.atlas import Atlas, Segment
from lensd.io.mapfile import Place, PlaceMap


def plan_segments(n: int, segment_places: int, overlap: int) -> list[tuple[int, int]]:
    """[(first, stop)] covering 0..n-1, each at most ``segment_places`` long, consecutive
    ones sharing ``overlap`` places (the last may share more, to end at n)."""
    if segment_places <= overlap:
        raise ValueError(f"a segment of {segment_places} places cannot overlap the next by {overlap}")
    if n <= segment_places:
        return [(0, n)]
    out, a = [], 0
    while True:
        b = min(a + segment_places, n)
        if b == n and out:
            a = max(min(a, n - segment_places), out[-1][0] + 1)
        out.append((a, min(a + segment_places, n)))
        if out[-1][1] >= n:
            return out
        a = out[-1][1] - overlap


def default_overlap(sequence_length: int) -> int:
    """Two sequence windows and a margin of two places for the position's uncertainty."""
    return 2 * int(sequence_length) + 2


def build_atlas(counts: np.ndarray, make: Callable[[np.ndarray, list[Place]], PlaceMap], *,
                segment_places: int, overlap: int, places: list[Place] | None = None,
                source: str = "", progress: Callable[[int, int], None] | None = None) -> Atlas:
    """One map per planned segment: ``make(counts[a:b], places[a:b] renumbered)``."""
    c = np.asarray(counts)
    n = len(c)
    places = places or [Place(i) for i in range(n)]
    plan = plan_segments(n, segment_places, overlap)
    segs = []
    for k, (a, b) in enumerate(plan):
        ps = [replace(p, index=j, name=p.name if p.name is not None else f"place {a + j}") for j, p in enumerate(places[a:b])]
        m = make(c[a:b], ps)
        m.training = dict(m.training, atlas_segment=k, atlas_first=a)
        segs.append(Segment(a, m, b""))
        if progress:
            progress(k + 1, len(plan))
    return Atlas(segs, overlap, source)


class SeamPilot:
    """Which segment of an atlas the chip should hold, from the along-route position.

    ``seams[k]`` is the middle of the overlap of segments k and k+1. On segment k the
    pilot moves to k+1 once the position is ``hysteresis`` places past seam k and back to
    k-1 once it is that far before seam k-1; both neighbours stay covered by the segment
    in use for half an overlap (at least a full sequence window) either side, so a swap
    is always inside the overlap. :meth:`ahead` is the neighbour the position approaches
    (within ``prepare_within`` places of its seam), for the loader to prepare early.
    """

    def __init__(self, atlas: Atlas, hysteresis: float = 1.0, prepare_within: float | None = None):
        self.seams = atlas.seams()
        self.n = len(atlas.segments)
        self.hysteresis = float(hysteresis)
        self.prepare_within = float(atlas.overlap * 2 if prepare_within is None else prepare_within)

    def target(self, current: int, position: float) -> int:
        k = current
        while k + 1 < self.n and position >= self.seams[k] + self.hysteresis:
            k += 1
        while k > 0 and position < self.seams[k - 1] - self.hysteresis:
            k -= 1
        return k

    def ahead(self, current: int, position: float) -> int | None:
        """The neighbour whose seam is nearer, when within ``prepare_within`` places."""
        options = []
        if current + 1 < self.n:
            options.append((abs(self.seams[current] - position), current + 1))
        if current > 0:
            options.append((abs(position - self.seams[current - 1]), current - 1))
        near = [o for o in options if o[0] <= self.prepare_within]
        return min(near)[1] if near else None


@dataclass
class Relocalisation:
    """The best segment for the last bins, or None: ``segment``, its ``place`` (segment
    index) and sequence ``score``; ``tried`` segments of ``of``; ``done`` all were tried
    (False: the CPU budget ran out first)."""

    segment: int | None
    place: int | None
    score: float
    tried: int
    of: int
    done: bool
    cpu_s: float = 0.0
    #: every tried segment's last sequence score (None: no answer), by segment
    scores: dict = field(default_factory=dict)


def relocalise(singles, activities, maps, length: int, *, budget_s: float | None = None,
               clock: Callable[[], float] = time.process_time, kind: str = "auto",
               stop: Callable[[], bool] | None = None) -> Relocalisation:
    """Which segment the last bins come from: each segment's own matcher (fresh) fed those
    bins' single-bin scores, the segment whose last sequence score is highest wins.

    ``singles[k]`` / ``activities[k]``: segment k's single-bin scores (B, places) and
    place-layer totals (B,) for the last B bins, or a callable returning both (computed
    lazily, e.g. the software Speck on the kept events: that is where the CPU goes).
    Stops when ``budget_s`` CPU seconds (``clock``) are spent, or ``stop()`` says so (the
    daemon is stopping), with the best so far.
    """
    from lensd.core.matching import matcher_for_map

    t0 = clock()
    best = Relocalisation(None, None, -np.inf, 0, len(maps), False)
    tried, found = 0, {}
    for k, m in enumerate(maps):
        if budget_s is not None and clock() - t0 >= budget_s or stop is not None and stop():
            break
        s, a = (singles[k](), None) if callable(singles[k]) else (singles[k], activities[k])
        if isinstance(s, tuple):
            s, a = s
        matcher = matcher_for_map(m, kind=kind, length=length)
        r = None
        for row, act in zip(np.asarray(s), np.asarray(a)):
            r = matcher.push(row, activity=float(act))
        tried += 1
        found[k] = None if r is None else float(r.score)
        if r is not None and r.score > best.score:
            best = Relocalisation(k, int(r.place), float(r.score), 0, len(maps), False)
    best.tried, best.done, best.cpu_s, best.scores = tried, tried == len(maps), clock() - t0, found
    return best
