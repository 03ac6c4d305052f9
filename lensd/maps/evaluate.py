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


#: The online matchers ``map choose`` tries on every map (the causal ones the daemon runs).
ONLINE_MATCHERS = ("paced", "flexible", "diagonal")


#: How sure ``map choose`` must be before it leaves the first map's own matcher: the one-sided
#: sign test's level over blocks of L queries (the usual 5 %, a statistical convention, not a
#: figure of any route). On repeats of ~40-90 queries a plain "highest Recall@1" choice
#: generalised worse than the default to the rest of the repeat (docs/accuracy.md, "Choosing
#: on your own route").
CHOICE_LEVEL = 0.05


def compare_pipelines(candidates, *, tolerance=3, length=10, numerics="chip", tolerance_mode="strict") -> list[dict]:
    """Every map with every online matcher on one labelled repeat of its route: what
    ``lensd map choose`` decides from. ``candidates``: ``(name, map, query counts, ground
    truth, responses or None)`` per map, the first the default (the map the route would get
    without a choice). One row per (map, matcher) — each map's own matcher first — with
    Recall@1, PR-AUC, recall at 100 % precision and, per query, whether its answer was right
    (``correct``: the queries with a true place, in order), every row at the same sequence
    ``length``.

    Why a labelled repeat and not a rule: neither map kind nor matcher wins on every kind of
    route (docs/accuracy.md), and a route's map traverse alone does not say which one will win
    on its repeats; a repeat with ground truth (positions, or a drive at the teach pace) can."""
    from lensd.maps import pipeline

    rows = []
    for name, m, q, gt, resp in candidates:
        if resp is None:  # once per map, not once per matcher
            resp = pipeline.responses(m, q, numerics)
        own = matcher_kind(m, "auto")
        for kind in (own, *(k for k in ONLINE_MATCHERS if k != own)):
            ev, seq, truth = evaluate_all(m, q, gt, tolerance=tolerance, length=length, matcher=kind, numerics=numerics,
                                          tolerance_mode=tolerance_mode, responses=resp)["lens"]
            has = truth.any(axis=1)
            right = truth[np.arange(len(seq)), np.argmax(seq, axis=1)][has]
            rows.append({"map": name, "kind": m.kind, "matcher": kind, "recall_at_1": float(ev.recall[1]),
                         "pr_auc": float(ev.pr_auc), "recall_at_100p": float(ev.recall_at_100p),
                         "correct": [bool(x) for x in right]})
    return rows


def sign_test(wins: int, losses: int) -> float:
    """One-sided sign test: the probability of at least ``wins`` of ``wins + losses`` fair
    coin flips (1 when there are none)."""
    n = wins + losses
    if n == 0:
        return 1.0
    return sum(math.comb(n, k) for k in range(wins, n + 1)) / 2.0 ** n


def fewest_blocks(level: float = CHOICE_LEVEL) -> int:
    """How many blocks of L queries the sign test of :func:`beats` needs at the least: the
    fewest ``n`` with ``2**-n < level`` (an alternative ahead in every one of them). 5 at 5 %."""
    n = 1
    while sign_test(n, 0) >= level:
        n += 1
    return n


def beats(row: dict, base: dict, length: int, level: float = CHOICE_LEVEL) -> bool:
    """Whether ``row`` is better than ``base`` beyond chance on the same queries: over
    consecutive blocks of ``length`` queries (an answer's sequence spans ``length`` bins, so
    neighbouring answers share evidence and single queries are not independent trials), the
    blocks where ``row`` got more right outnumber those where it got fewer, by a one-sided
    sign test at ``level``."""
    a, b = np.asarray(row["correct"], float), np.asarray(base["correct"], float)
    L = max(1, int(length))
    n = min(len(a), len(b)) // L
    if n < 1:
        return False
    a = a[: n * L].reshape(n, L).mean(axis=1)
    b = b[: n * L].reshape(n, L).mean(axis=1)
    return sign_test(int((a > b).sum()), int((a < b).sum())) < level


def best_pipeline(rows: list[dict], length: int = 1, level: float = CHOICE_LEVEL) -> int:
    """The row ``map choose`` takes: the first row (the default) unless other rows
    :func:`beats` it; then, of those, the one with the highest Recall@1 (the earlier of equals)."""
    if not rows:
        raise ValueError("no pipelines to choose from")
    best = 0
    for i, r in enumerate(rows[1:], 1):
        if beats(r, rows[0], length, level) and r["recall_at_1"] > rows[best]["recall_at_1"]:
            best = i
    return best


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
