"""Place recognition metrics: Recall@N, precision-recall, PR AUC, recall at 100 % precision.

One orientation everywhere: score and truth matrices are ``(queries, references)``, the
layout of the shipped Brisbane ground truth, and a higher score is a better match (turn a
distance ``d`` into a score with ``-d``). The number of queries and references may differ.
Queries that have no true reference at all are left out of every figure (as the original
LENS evaluation does) and counted in ``Evaluation.queries_without_truth``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RECALL_NS = (1, 5, 10, 15, 20, 25)
GT_MODES = ("tolerance", "paper")
"""How ground truth and tolerance are scored (``--gt-mode``): ``tolerance``, lensd's reading
(any place within the tolerance is a hit); ``paper``, the original LENS code's convention
(:func:`paper_scores`: a hit is a hard ground-truth place, the rest of the tolerance band
is set to the matrix minimum first)."""


def tolerance_truth(gt: np.ndarray, k: int, mode: str = "strict") -> np.ndarray:
    """Widen a (queries x references) ground truth by a tolerance of +/- ``k`` places.

    ``strict``: reference r is true for query q when it lies within k places of one of q's
    own true references. ``square``: the original LENS code's reading, a binary dilation
    with a (2k+1) x (2k+1) square, so a reference true for a *neighbouring* query counts
    too (more lenient where the query traverse stops). Returns a bool matrix.
    """
    g = np.asarray(gt) > 0
    if g.ndim != 2:
        raise ValueError(f"ground truth must be 2-D (queries x references), got shape {g.shape}")
    if k < 0:
        raise ValueError(f"tolerance must be >= 0, got {k}")
    if mode not in ("strict", "square"):
        raise ValueError(f"tolerance mode must be 'strict' or 'square', got {mode!r}")
    out = g.copy()
    for d in range(1, k + 1):  # dilate along references: k shifted ORs, no scipy needed
        out[:, d:] |= g[:, :-d]
        out[:, :-d] |= g[:, d:]
    if mode == "square":
        wide = out.copy()
        for d in range(1, k + 1):
            wide[d:, :] |= out[:-d, :]
            wide[:-d, :] |= out[d:, :]
        out = wide
    return out


def paper_scores(scores: np.ndarray, hard: np.ndarray, soft: np.ndarray) -> np.ndarray:
    """The original LENS code's (and Schubert et al.'s *VPR tutorial*, 2023) hard/soft ground
    truth: every score that is in the soft ground truth but not in the hard one is set to the
    matrix minimum before ranking, so a near miss neither counts nor takes a rank from the
    hard place. Score with the returned matrix against ``hard``."""
    s = np.array(scores, dtype=np.float64, copy=True)
    h = np.asarray(hard) > 0
    sf = np.asarray(soft) > 0
    if s.shape != h.shape or s.shape != sf.shape:
        raise ValueError(f"scores {s.shape}, hard {h.shape} and soft {sf.shape} ground truth must be equal shapes")
    if s.size:
        s[sf & ~h] = s.min()
    return s


def _check(scores: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64)
    t = np.asarray(truth) > 0
    if s.ndim != 2 or s.shape != t.shape:
        raise ValueError(f"scores {s.shape} and truth {t.shape} must be equal 2-D shapes")
    if not np.isfinite(s).all():
        raise ValueError("scores contain NaN or inf")
    return s, t


def ranking(scores: np.ndarray) -> np.ndarray:
    """References per query, best first. Ties go to the lower reference index (stable)."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), axis=1, kind="stable")


def recall_at_n(scores: np.ndarray, truth: np.ndarray, ns=RECALL_NS) -> dict[int, float]:
    """Fraction of queries (with any truth) whose N best references hold a true one."""
    s, t = _check(scores, truth)
    has = t.any(axis=1)
    if not has.any():
        return {int(n): 0.0 for n in ns}
    s, t = s[has], t[has]
    order = ranking(s)
    hit = np.take_along_axis(t, order, axis=1)
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), s.shape[1])  # rank of first hit
    return {int(n): float(np.mean(first < n)) for n in ns}


def pr_curve(scores: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Single-best-match precision-recall curve over every distinct confidence threshold.

    Each query proposes its best reference with that reference's score as confidence;
    accepting all proposals at or above a threshold gives one (precision, recall) point.
    Recall is over the queries that have a true reference. Returns ``(precision, recall,
    thresholds)``, thresholds descending, starting from the point (precision 1, recall 0).
    """
    s, t = _check(scores, truth)
    has = t.any(axis=1)
    best = ranking(s)[:, 0]
    conf = s[np.arange(len(s)), best]
    correct = t[np.arange(len(s)), best]
    order = np.argsort(-conf, kind="stable")
    conf, correct = conf[order], correct[order]
    # one point per distinct threshold: the last index of each run of equal confidences
    last = np.r_[np.nonzero(np.diff(conf))[0], len(conf) - 1] if len(conf) else np.array([], int)
    tp = np.cumsum(correct)[last]
    accepted = last + 1
    positives = max(int(has.sum()), 1)
    precision = np.r_[1.0, tp / accepted]
    recall = np.r_[0.0, tp / positives]
    thresholds = np.r_[np.inf, conf[last]]
    return precision, recall, thresholds


def pr_auc(precision: np.ndarray, recall: np.ndarray) -> float:
    """Area under the PR curve, step-wise (average precision): sum of dRecall * precision."""
    r = np.asarray(recall, dtype=np.float64)
    p = np.asarray(precision, dtype=np.float64)
    return float(np.sum(np.diff(r) * p[1:]))


def recall_at_100p(precision: np.ndarray, recall: np.ndarray) -> float:
    """Highest recall reached while every accepted match is correct."""
    p = np.asarray(precision)
    r = np.asarray(recall)
    ok = p >= 1.0 - 1e-12
    return float(r[ok].max()) if ok.any() else 0.0


@dataclass
class Evaluation:
    """All figures for one score matrix against one (tolerance-widened) truth."""

    recall: dict[int, float]
    pr_auc: float
    recall_at_100p: float
    queries: int
    references: int
    queries_without_truth: int
    precision_curve: np.ndarray = field(repr=False)
    recall_curve: np.ndarray = field(repr=False)

    def as_json(self) -> dict:
        return {
            "recall": {str(n): round(v, 4) for n, v in self.recall.items()},
            "pr_auc": round(self.pr_auc, 4),
            "recall_at_100p": round(self.recall_at_100p, 4),
        }


def evaluate(scores: np.ndarray, truth: np.ndarray, ns=RECALL_NS, hard: np.ndarray | None = None) -> Evaluation:
    """Recall@N, PR curve, PR AUC and recall at 100 % precision in one go. With ``hard``
    (the ``paper`` convention), ``truth`` is the soft ground truth: the scores go through
    :func:`paper_scores` and are scored against ``hard``."""
    if hard is not None:
        scores, truth = paper_scores(scores, hard, truth), np.asarray(hard) > 0
    s, t = _check(scores, truth)
    p, r, _ = pr_curve(s, t)
    return Evaluation(
        recall=recall_at_n(s, t, ns),
        pr_auc=pr_auc(p, r),
        recall_at_100p=recall_at_100p(p, r),
        queries=s.shape[0],
        references=s.shape[1],
        queries_without_truth=int((~t.any(axis=1)).sum()),
        precision_curve=p,
        recall_curve=r,
    )
