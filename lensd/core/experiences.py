"""Experiences: several output neurons of one place (a map that learns from every repeat).

Large teach-and-repeat systems (VT&R's multi-experience localisation) keep each repeat of a
route as another *experience* of the same places rather than as new places; that is what
carries them through light and weather changes. A lensd map does the same with its place
layer: an extension that revisits mapped places appends output neurons (trained on the
repeat, exactly as new places are) that stand for *existing* places.

The map says which place each neuron stands for in ``matching["experiences"]``: one place
id per output neuron, absent when every neuron is its own place (every map before this).
Rules (checked by :func:`experience_of`): place ids are ``0..P-1``; the first neuron of each
place (its *root*, whose :class:`~lensd.io.mapfile.Place` gives the place's name and
position) comes in place order, so a map's old places keep their ids whatever is added; a
neuron is either a root or a later experience of an earlier root.

The host merges by place: single-bin scores over neurons (N) become scores over places (P)
by the best experience (:func:`merge`), before sequence matching, so the matchers, the pose
track, the ground truth and every message see places; the chip runs all N neurons (the fit
check counts neurons).
"""
from __future__ import annotations

from typing import Any

import numpy as np

KEY = "experiences"


class ExperienceError(ValueError):
    """``matching.experiences`` does not follow the rules (see the module docstring)."""


def experience_of(m: Any) -> np.ndarray | None:
    """The place id of every output neuron, or None when each neuron is its own place."""
    raw = m.matching.get(KEY)
    if raw is None:
        return None
    n = len(m.places)
    if not isinstance(raw, (list, tuple)) or len(raw) != n:
        raise ExperienceError(f"matching.{KEY} must list one place id per output neuron ({n}), "
                              f"got {len(raw) if isinstance(raw, (list, tuple)) else type(raw).__name__}")
    if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) for v in raw):
        raise ExperienceError(f"matching.{KEY} must hold integers")
    a = np.asarray(raw, dtype=np.int64)
    nxt = 0
    for i, v in enumerate(a):
        if v == nxt:
            nxt += 1
        elif not 0 <= v < nxt:
            raise ExperienceError(f"matching.{KEY}[{i}] = {int(v)}: a neuron is the next place ({nxt}) or an "
                                  f"experience of an earlier one (0..{nxt - 1})")
    return a


def n_places(m: Any) -> int:
    """How many places the map has (its neurons, less the extra experiences)."""
    e = experience_of(m)
    return len(m.places) if e is None else int(e.max()) + 1 if len(e) else 0


def roots(m: Any) -> np.ndarray:
    """The neuron index of each place's root (first experience), in place order."""
    e = experience_of(m)
    if e is None:
        return np.arange(len(m.places))
    _, first = np.unique(e, return_index=True)
    return first


def place_list(m: Any) -> list:
    """The map's places (``Place`` with ``index`` = place id), from their roots."""
    from dataclasses import replace

    if experience_of(m) is None:
        return list(m.places)
    return [replace(m.places[r], index=i) for i, r in enumerate(roots(m))]


def counts(m: Any) -> np.ndarray:
    """Experiences per place."""
    e = experience_of(m)
    return np.ones(len(m.places), dtype=np.int64) if e is None else np.bincount(e, minlength=n_places(m))


def merge(m: Any, per_neuron: np.ndarray) -> np.ndarray:
    """(..., N) values per neuron -> (..., P) per place: the best (max) of its experiences.
    Unchanged (the same array) for a map without experiences."""
    e = experience_of(m)
    if e is None:
        return per_neuron
    v = np.asarray(per_neuron, dtype=np.float64)
    out = np.full(v.shape[:-1] + (int(e.max()) + 1,), -np.inf)
    for j in range(v.shape[-1]):
        np.maximum(out[..., e[j]], v[..., j], out=out[..., e[j]])
    return out


def summary(m: Any) -> dict:
    """For reports: places, neurons, the places with more than one experience."""
    c = counts(m)
    return {"places": int(len(c)), "neurons": int(len(m.places)), "places_with_experiences": int((c > 1).sum()),
            "experiences": int(c.sum() - len(c))}
