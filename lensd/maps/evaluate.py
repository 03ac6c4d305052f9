"""Evaluating a map on a query traverse: LENS (and SAD) sequence matching against a ground
truth, with the map's own matcher. Arrays in, figures out; the command line reads the files."""
from __future__ import annotations

import math

import numpy as np


def frame_scale(m) -> float:
    """How the map's PNG frames relate to its input units: ``lensd demo-data`` writes event
    counts x 8 as 8-bit frames of a map made from the counts themselves (the map records
    ``training.frame_scale``); maps trained from frames take them as they are (1)."""
    try:
        s = float(m.training.get("frame_scale", 1.0))
    except (TypeError, ValueError):
        return 1.0
    return s if math.isfinite(s) and s > 0 else 1.0


def evaluate_all(m, q_counts, gt, *, r_counts=None, tolerance=3, length=10, matcher="online",
                 numerics="chip", tolerance_mode="strict", progress=None, responses=None):
    """LENS (and SAD, given reference counts) figures: a dict of Evaluation and matrices.
    ``responses`` (Q, P) stands in for the map's responses to ``q_counts`` (e.g. the
    software Speck's counts on a query's events)."""
    from lensd.core import matching, metrics
    from lensd.maps import pipeline

    truth = metrics.tolerance_truth(gt, tolerance, tolerance_mode)
    out = {}
    if progress:
        progress.stage(3, 4, f"LENS responses of {len(q_counts)} queries ({numerics} numerics)")
    resp = pipeline.responses(m, q_counts, numerics) if responses is None else responses
    singles = {"lens": pipeline.scores(m, resp, numerics)}
    if r_counts is not None:
        singles["sad"] = matching.standardise_rows(-matching.sad_distance(q_counts, r_counts))
    kind = matcher_kind(m, matcher)
    for name, single in singles.items():
        if progress:
            progress.stage(4, 4, f"{name.upper()} sequence matching (L={length}, {kind} matcher)")
        if kind == "offline":
            out[name] = pipeline.evaluate_sequence(single, truth, length, "offline")
            continue
        if name == "lens":  # the map's own matcher, gated on place-layer spike totals
            mt = matching.matcher_for_map(m, kind=kind, length=length, numerics=numerics)
            act = resp.sum(axis=1)
        elif kind in ("flexible", "paced"):  # SAD, same matcher, gated on the frames' event totals
            gate, usable = matching.activity_gate(np.asarray(r_counts, float).reshape(len(r_counts), -1).sum(axis=1))
            cls = matching.FlexibleMatcher if kind == "flexible" else matching.PacedMatcher
            mt = cls(single.shape[1], length, gate=gate, usable=usable)
            act = np.asarray(q_counts, float).reshape(len(q_counts), -1).sum(axis=1)
        else:
            mt, act = matching.OnlineMatcher(single.shape[1], length), None
        out[name] = pipeline.evaluate_sequence(single, truth, length, mt, activity=act)
    return out


def matcher_kind(m, matcher: str) -> str:
    """``--matcher``: auto (the map's own), diagonal (= online), flexible, paced, offline."""
    if matcher == "online":
        return "diagonal"
    if matcher == "auto":
        return str(m.matching.get("kind", "diagonal"))
    return matcher
