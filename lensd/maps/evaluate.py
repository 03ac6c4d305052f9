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
                 numerics="chip", tolerance_mode="strict", progress=None, responses=None, gt_mode="tolerance"):
    """LENS (and SAD, given reference counts) figures: a dict of Evaluation and matrices.
    ``gt_mode`` ``"paper"``: ``gt`` is the hard ground truth and the tolerance band the soft
    one, scored by the original LENS convention (:func:`lensd.core.metrics.paper_scores`).
    ``responses`` (Q, P) stands in for the map's responses to ``q_counts`` (e.g. the
    software Speck's counts on a query's events)."""
    from lensd.core import matching, metrics
    from lensd.maps import pipeline

    if gt_mode not in metrics.GT_MODES:
        raise ValueError(f"gt mode must be one of {', '.join(metrics.GT_MODES)}, got {gt_mode!r}")
    truth = metrics.tolerance_truth(gt, tolerance, tolerance_mode)
    hard = (np.asarray(gt) > 0) if gt_mode == "paper" else None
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
            out[name] = pipeline.evaluate_sequence(single, truth, length, "offline", hard=hard)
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
        out[name] = pipeline.evaluate_sequence(single, truth, length, mt, activity=act, hard=hard)
    return out


def matcher_kind(m, matcher: str) -> str:
    """``--matcher``: auto (the map's own), diagonal (= online), flexible, paced, offline."""
    if matcher == "online":
        return "diagonal"
    if matcher == "auto":
        return str(m.matching.get("kind", "diagonal"))
    return matcher


MATCH_COLUMNS = ("query", "method", "best_place", "score", "margin", "correct", "ground_truth")
"""``lensd eval --matches FILE.csv``: one row per query and method (lens, sad)."""


def match_rows(method: str, seq, gt, truth, length: int, offline: bool = False, gt_mode: str = "tolerance"):
    """The rows of ``--matches`` for one method: ``seq`` the sequence scores (what
    :func:`lensd.maps.pipeline.evaluate_sequence` returns, warm-up rows already cut), ``gt``
    the full (queries x places) ground truth as given, ``truth`` the tolerance-widened one.
    ``query`` and ``best_place`` are indices of the whole traverse and map; ``score`` the best
    place's sequence score and ``margin`` its lead over the second; ``correct`` per
    ``gt_mode`` (tolerance: the best place is within the tolerance; paper: it is a hard
    ground-truth place after the soft band was set to the minimum, and the best place and
    score are then those of that ranking); ``ground_truth`` the query's own places
    (``;``-separated, without the tolerance)."""
    from lensd.core import metrics

    off = length - 1
    cut = (slice(off, None), slice(off, None)) if offline else (slice(off, None),)
    g = np.asarray(gt)[cut] > 0
    t = np.asarray(truth)[cut] > 0
    s = np.asarray(seq, dtype=np.float64)
    if gt_mode == "paper":
        s, t = metrics.paper_scores(s, g, t), g
    col = off if offline else 0
    order = metrics.ranking(s)
    rows = []
    for i in range(len(s)):
        best = int(order[i, 0])
        second = float(s[i, order[i, 1]]) if s.shape[1] > 1 else float("nan")
        rows.append({"query": i + off, "method": method, "best_place": best + col, "score": float(s[i, best]),
                     "margin": float(s[i, best]) - second, "correct": bool(t[i, best]),
                     "ground_truth": ";".join(str(int(j) + col) for j in np.flatnonzero(g[i]))})
    return rows


def write_matches(path, rows) -> None:
    """``--matches`` as CSV (header :data:`MATCH_COLUMNS`; floats to 6 significant digits,
    ``correct`` 1/0)."""
    import csv

    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(MATCH_COLUMNS)
        for r in rows:
            w.writerow([r["query"], r["method"], r["best_place"], f"{r['score']:.6g}", f"{r['margin']:.6g}",
                        int(r["correct"]), r["ground_truth"]])
