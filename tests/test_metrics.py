"""Place recognition metrics on small hand-made matrices with known answers."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lensd.core import metrics
from lensd.core.metrics import (
    evaluate,
    pr_auc,
    pr_curve,
    recall_at_100p,
    recall_at_n,
    tolerance_truth,
)

# ----- Recall@N ---------------------------------------------------------------------


def test_recall_at_n_hand_example():
    # 3 queries x 4 references; the true reference is at rank 1, 2 and 4 respectively.
    scores = np.array(
        [
            [0.9, 0.1, 0.2, 0.3],  # truth 0: rank 1
            [0.5, 0.8, 0.1, 0.0],  # truth 0: rank 2
            [0.4, 0.3, 0.2, 0.1],  # truth 3: rank 4
        ]
    )
    truth = np.zeros((3, 4))
    truth[0, 0] = truth[1, 0] = truth[2, 3] = 1
    r = recall_at_n(scores, truth, ns=(1, 2, 3, 4, 10))
    assert r == {1: pytest.approx(1 / 3), 2: pytest.approx(2 / 3), 3: pytest.approx(2 / 3), 4: 1.0, 10: 1.0}


def test_recall_ties_go_to_the_lower_reference_index():
    scores = np.array([[1.0, 1.0, 0.0], [0.0, 2.0, 2.0]])
    high = np.array([[0, 1, 0], [0, 0, 1]])  # the true reference is the higher index of the tie
    low = np.array([[1, 0, 0], [0, 1, 0]])
    assert recall_at_n(scores, high, ns=(1, 2)) == {1: 0.0, 2: 1.0}
    assert recall_at_n(scores, low, ns=(1,)) == {1: 1.0}
    # the PR curve proposes the same best match
    assert pr_curve(scores, high)[1][-1] == 0.0
    assert pr_curve(scores, low)[1][-1] == 1.0


def test_queries_without_truth_are_excluded():
    scores = np.array([[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])
    truth = np.array([[0, 1], [0, 0], [0, 0]])  # only query 0 has a true reference
    assert recall_at_n(scores, truth, ns=(1,))[1] == 1.0
    ev = evaluate(scores, truth, ns=(1,))
    assert ev.queries_without_truth == 2
    assert ev.queries == 3


def test_no_truth_at_all_gives_zero_recall():
    assert recall_at_n(np.ones((2, 3)), np.zeros((2, 3)), ns=(1, 2)) == {1: 0.0, 2: 0.0}


def test_recall_with_more_references_than_queries():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=(2, 5))
    truth = np.zeros((2, 5), bool)
    truth[0, np.argmax(scores[0])] = True  # query 0: best is true
    truth[1, np.argmin(scores[1])] = True  # query 1: worst is true (rank 5)
    r = recall_at_n(scores, truth, ns=(1, 4, 5))
    assert r == {1: 0.5, 4: 0.5, 5: 1.0}


def test_recall_with_more_queries_than_references():
    scores = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    truth = np.array([[1, 0], [1, 0], [1, 0], [0, 1], [0, 1]])
    assert recall_at_n(scores, truth, ns=(1, 2)) == {1: pytest.approx(3 / 5), 2: 1.0}


# ----- tolerance ----------------------------------------------------------------------


def _jump_gt():
    # query 0 at reference 0, query 1 at reference 3 (the traverse jumps), query 2 at 4.
    gt = np.zeros((3, 6))
    gt[0, 0] = gt[1, 3] = gt[2, 4] = 1
    return gt


def test_tolerance_strict_hand_example():
    got = tolerance_truth(_jump_gt(), 1, "strict")
    want = np.array(
        [
            [1, 1, 0, 0, 0, 0],
            [0, 0, 1, 1, 1, 0],
            [0, 0, 0, 1, 1, 1],
        ],
        bool,
    )
    assert got.dtype == bool
    np.testing.assert_array_equal(got, want)


def test_tolerance_square_counts_a_neighbouring_querys_reference():
    got = tolerance_truth(_jump_gt(), 1, "square")
    want = np.array(
        [
            [1, 1, 1, 1, 1, 0],  # references 2..4 come from query 1's truth
            [1, 1, 1, 1, 1, 1],
            [0, 0, 1, 1, 1, 1],
        ],
        bool,
    )
    np.testing.assert_array_equal(got, want)
    strict = tolerance_truth(_jump_gt(), 1, "strict")
    assert not strict[0, 3] and got[0, 3]  # the difference the two readings make
    assert (got >= strict).all()  # square is never stricter


def test_tolerance_zero_is_identity_and_default_is_strict():
    gt = _jump_gt()
    np.testing.assert_array_equal(tolerance_truth(gt, 0, "square"), gt > 0)
    np.testing.assert_array_equal(tolerance_truth(gt, 2), tolerance_truth(gt, 2, "strict"))


@pytest.mark.parametrize("args", [(1, "diamond"), (-1, "strict")])
def test_tolerance_rejects_bad_arguments(args):
    with pytest.raises(ValueError):
        tolerance_truth(_jump_gt(), *args)


def test_tolerance_rejects_non_2d():
    with pytest.raises(ValueError, match="2-D"):
        tolerance_truth(np.zeros(5), 1)


# ----- precision-recall -------------------------------------------------------------


def _four_queries():
    # Each query's best reference and confidence: ranked by confidence the proposals are
    # correct, correct, wrong, correct.
    scores = np.array(
        [
            [0.9, 0.1, 0.0],  # best 0 (conf 0.9), true 0: correct
            [0.0, 0.8, 0.1],  # best 1 (conf 0.8), true 1: correct
            [0.7, 0.0, 0.2],  # best 0 (conf 0.7), true 2: wrong
            [0.0, 0.1, 0.6],  # best 2 (conf 0.6), true 2: correct
        ]
    )
    truth = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]])
    return scores, truth


def test_pr_curve_hand_example():
    p, r, thr = pr_curve(*_four_queries())
    np.testing.assert_allclose(p, [1, 1, 1, 2 / 3, 3 / 4])
    np.testing.assert_allclose(r, [0, 0.25, 0.5, 0.5, 0.75])
    assert thr[0] == np.inf
    np.testing.assert_allclose(thr[1:], [0.9, 0.8, 0.7, 0.6])


def test_pr_curve_end_points():
    rng = np.random.default_rng(1)
    scores = rng.normal(size=(30, 20))
    truth = rng.random((30, 20)) < 0.1
    p, r, thr = pr_curve(scores, truth)
    assert (p[0], r[0]) == (1.0, 0.0)
    # accepting every proposal: recall is Recall@1, precision is hits over all queries
    assert r[-1] == pytest.approx(recall_at_n(scores, truth, ns=(1,))[1])
    hits = truth[np.arange(30), scores.argmax(axis=1)].sum()
    assert p[-1] == pytest.approx(hits / 30)


def test_pr_curve_recall_monotone_and_thresholds_descending():
    rng = np.random.default_rng(2)
    scores = np.round(rng.normal(size=(50, 40)), 1)  # rounding makes confidence ties
    truth = rng.random((50, 40)) < 0.2
    p, r, thr = pr_curve(scores, truth)
    assert len(p) == len(r) == len(thr)
    assert (np.diff(r) >= 0).all()
    assert (np.diff(thr) < 0).all()  # one point per distinct threshold
    assert ((p >= 0) & (p <= 1)).all()


def test_pr_curve_equal_confidences_form_one_point():
    scores = np.array([[0.5, 0.0], [0.0, 0.5]])
    truth = np.array([[1, 0], [1, 0]])  # first correct, second wrong, same confidence
    p, r, _ = pr_curve(scores, truth)
    np.testing.assert_allclose(p, [1.0, 0.5])
    np.testing.assert_allclose(r, [0.0, 0.5])
    assert recall_at_100p(p, r) == 0.0  # no threshold separates the right from the wrong


def test_pr_auc_of_a_perfect_ranking_is_one():
    rng = np.random.default_rng(3)
    scores = rng.normal(size=(25, 25))
    truth = np.zeros((25, 25), bool)
    truth[np.arange(25), scores.argmax(axis=1)] = True
    p, r, _ = pr_curve(scores, truth)
    assert pr_auc(p, r) == pytest.approx(1.0)
    assert recall_at_100p(p, r) == 1.0


def test_pr_auc_and_recall_at_100p_hand_example():
    p, r, _ = pr_curve(*_four_queries())
    assert pr_auc(p, r) == pytest.approx(0.25 + 0.25 + 0.25 * 0.75)
    assert recall_at_100p(p, r) == 0.5


def test_recall_at_100p_when_the_most_confident_is_wrong():
    scores = np.array([[0.9, 0.0], [0.0, 0.5]])
    truth = np.array([[0, 1], [0, 1]])
    p, r, _ = pr_curve(scores, truth)
    assert recall_at_100p(p, r) == 0.0
    assert pr_auc(p, r) == pytest.approx(0.5 * 0.5)


# ----- evaluate -------------------------------------------------------------------------


def test_evaluate_is_consistent_with_the_parts():
    rng = np.random.default_rng(4)
    scores = rng.normal(size=(40, 30))
    truth = rng.random((40, 30)) < 0.05
    truth[:3] = False  # some queries without truth
    ev = evaluate(scores, truth)
    assert ev.recall == recall_at_n(scores, truth)
    p, r, _ = pr_curve(scores, truth)
    np.testing.assert_array_equal(ev.precision_curve, p)
    np.testing.assert_array_equal(ev.recall_curve, r)
    assert ev.pr_auc == pytest.approx(pr_auc(p, r))
    assert ev.recall_at_100p == pytest.approx(recall_at_100p(p, r))
    assert (ev.queries, ev.references) == (40, 30)
    assert ev.queries_without_truth == int((~truth.any(axis=1)).sum())
    j = ev.as_json()
    assert set(j) == {"recall", "pr_auc", "recall_at_100p"}
    assert j["recall"]["1"] == round(ev.recall[1], 4)


@pytest.mark.parametrize(
    "fn", [recall_at_n, pr_curve, evaluate], ids=["recall_at_n", "pr_curve", "evaluate"]
)
def test_shape_mismatch_is_an_error(fn):
    with pytest.raises(ValueError, match="shape"):
        fn(np.zeros((3, 4)), np.zeros((4, 3)))
    with pytest.raises(ValueError):
        fn(np.zeros(4), np.zeros(4))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize(
    "fn", [recall_at_n, pr_curve, evaluate], ids=["recall_at_n", "pr_curve", "evaluate"]
)
def test_non_finite_scores_are_an_error(fn, bad):
    s = np.zeros((3, 3))
    s[1, 2] = bad
    with pytest.raises(ValueError, match="NaN"):
        fn(s, np.eye(3))


# --- the original LENS code's convention (--gt-mode paper) ------------------------------------

FIGURE3 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lens-figure3"


def test_paper_scores_hide_the_soft_band_and_score_against_the_hard_place():
    s = np.array([[0.2, 0.9, 0.15, 0.1],   # near miss (place 1) is best: it is hidden, the hard place 0 wins
                  [0.8, 0.3, 0.7, 0.0],   # place 0 (soft) hidden; 2 (soft) hidden; 1 ranks first
                  [0.0, 0.1, 0.2, 0.9]])  # place 3 (soft) hidden, 2 ranks first
    hard = np.eye(3, 4, dtype=bool)
    soft = metrics.tolerance_truth(hard, 1)
    p = metrics.paper_scores(s, hard, soft)
    assert p[0, 1] == 0.0 and p[1, 0] == 0.0 and p[1, 2] == 0.0 and p[2, 3] == 0.0 and p[0, 0] == 0.2
    assert metrics.evaluate(s, soft, ns=(1,), hard=hard).recall == {1: 1.0}
    assert metrics.evaluate(s, soft, ns=(1,)).recall == {1: 1.0}
    # lensd's reading counts a near miss; the paper's does not when it beats the hard place only via the band
    s2 = np.array([[0.1, 0.9, 0.0, 0.5]])
    h2 = np.array([[True, False, False, False]])
    assert metrics.evaluate(s2, metrics.tolerance_truth(h2, 1), ns=(1,)).recall == {1: 1.0}
    assert metrics.evaluate(s2, metrics.tolerance_truth(h2, 1), ns=(1, 2), hard=h2).recall == {1: 0.0, 2: 1.0}


@pytest.mark.skipif(not (FIGURE3 / "indoor" / "similarity_matrix.npy").is_file(),
                    reason="../shared/data/lens-figure3 (the paper's Speck2f output) is not here")
def test_paper_mode_reproduces_the_papers_indoor_table_exactly():
    d = FIGURE3 / "indoor"
    s = np.load(d / "similarity_matrix.npy")
    removed = json.loads((d / "removed_indexes.txt").read_text())
    s = np.delete(s, removed, axis=0)
    hard = np.eye(*s.shape, dtype=bool)  # after the drop, query q is place q
    soft = metrics.tolerance_truth(hard, 2)
    table = [row.split(",") for row in (d / "SADvLENS_indoor.csv").read_text().split()[1:]]
    ns = tuple(int(r[0]) for r in table)
    got = metrics.evaluate(s, soft, ns=ns, hard=hard).recall
    assert {n: round(v, 2) for n, v in got.items()} == {int(r[0]): float(r[2]) for r in table}
    assert got[1] == pytest.approx(0.36) and got[5] == pytest.approx(41 / 75)
    # lensd's own reading gives more on the same matrix
    assert all(v > got[n] for n, v in metrics.evaluate(s, soft, ns=ns).recall.items())
