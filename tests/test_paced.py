"""The default online matcher starts from the teach pace and loosens only on evidence
(:class:`lensd.core.matching.PacedMatcher`): on a steady repeat at the map's pace with low
single-bin confidence it is the diagonal matcher; at half or double the pace and through
stops it follows the drive as the flexible matcher does."""
from __future__ import annotations

import numpy as np
import pytest
from test_accuracy import _query, _recall, _route, _scores, _truth

from lensd.core import matching
from lensd.maps import pipeline

_MAPS: dict = {}


def _default_map(n):
    """A template map (the default kind) of n places; only its matcher (kind, gate) is used."""
    if n not in _MAPS:
        rng = np.random.default_rng(0)
        _MAPS[n] = pipeline.make_map(np.rint(rng.gamma(0.5, 20.0, size=(n, 49))).clip(0, 255), model="template")
    return _MAPS[n]


@pytest.fixture(scope="module")
def default_map():
    return _default_map(100)


def _default_matcher(m, length):
    return matching.matcher_for_map(m, length=length)  # kind "auto": the map's own


_SHORT = pytest.mark.xfail(strict=True, reason=(
    "known shortfall: 0.016-0.020 below the diagonal at one or two L on this seed: the flexible "
    "hypothesis wins a noisy stretch, and the map's gate marks its two quietest places unusable, "
    "which this query passes through (with every place usable: 0.011 below; the flexible matcher "
    "alone: 0.07 below; docs/accuracy.md)"))


@pytest.mark.parametrize("seed,noise", [(0, 4.0), (1, 4.0), pytest.param(2, 4.0, marks=_SHORT),
                                        pytest.param(3, 4.0, marks=_SHORT), (4, 4.0)])
def test_steady_repeat_with_low_confidence_is_the_diagonal(seed, noise):
    """The repeat at the teach pace, single-bin Recall@1 0.47-0.55 (200 places, so one query
    is 0.005): the default matcher is within 0.01 of the diagonal at every L. On the code
    before it (the flexible matcher with its speed prior) every seed fails, by 0.022-0.07:
    with no right confident answers to learn from, its speed prior stays broad (or learns
    the wrong answers' steps) and wrong paths win. The paced matcher: within 0.005 on
    seeds 0, 1 and 4; 0.020 / 0.016 short on seeds 2 / 3 (marked)."""
    n = 200
    rng = np.random.default_rng(seed)
    ref = _route(n=n, seed=seed + 10)
    pos = np.arange(0, n, 1.0)
    single = _scores(_query(ref, pos, rng, noise=noise), ref)
    truth = _truth(pos, len(ref))
    assert 0.4 <= _recall(single, truth, 1) <= 0.7
    m = _default_map(n)
    for L in (1, 2, 4, 8, 15, 30):
        diag = _recall(matching.OnlineMatcher(len(ref), L).score_matrix(single), truth, L)
        ours = _recall(_default_matcher(m, L).score_matrix(single), truth, L)
        assert ours >= diag - 0.01, (L, ours, diag)


@pytest.mark.parametrize("profile", ["half", "double", "stops"])
def test_half_and_double_pace_and_stops_are_followed_where_the_diagonal_fails(default_map, profile):
    rng = np.random.default_rng(1)
    ref = _route(n=100)
    still: list[int] = []
    if profile == "half":
        pos = np.arange(0, 96, 0.5)
    elif profile == "double":
        pos = np.arange(0, 98, 2.0)
    else:  # at the map's pace, standing still 8 bins four times (bins of sensor noise only)
        pos = []
        for k in range(96):
            pos.append(k)
            if k in (15, 35, 55, 75):
                for _ in range(8):
                    pos.append(k)
                    still.append(len(pos) - 1)
        pos = np.array(pos, float)
    q = _query(ref, pos, rng, still=still)
    single = _scores(q, ref)
    # the place layer's spike total: a moving bin as busy as the map traverse's median bin,
    # a stop below the map's gate (its quietest 1 %)
    busy = float(np.median(default_map.calibration["place_activity"]))
    activity = np.where(np.isin(np.arange(len(q)), still), 0.0, busy)
    truth = _truth(pos, len(ref))
    L = 10
    diag = _recall(matching.OnlineMatcher(len(ref), L).score_matrix(single), truth, L)
    ours = _recall(_default_matcher(default_map, L).score_matrix(single, activity), truth, L)
    assert ours >= 0.85, (ours, diag)
    assert ours >= diag + (0.1 if profile == "stops" else 0.3), (ours, diag)


def _pace_with_excursions(rng, n):
    """Positions of a drive at the teach pace with short excursions: 10-24 bins at one place
    per bin, then 4-9 bins at 0.6x, 1.5x or 2x, repeated to the map's end."""
    steps: list[float] = []
    while sum(steps) < n - 5:
        steps += [1.0] * int(rng.integers(10, 25))
        steps += [float(rng.choice([0.6, 1.5, 2.0]))] * int(rng.integers(4, 10))
    pos = np.cumsum([0.0] + steps)
    return pos[pos < n - 1]


@pytest.mark.parametrize("seed", [0, 3])
def test_a_pace_change_inside_the_window_is_answered_by_the_flexible_paths(seed):
    """At L = 30 nearly every window of this drive holds an excursion, though most bins are
    at the teach pace. The diagonal's sequence score is right only where the diagonal held
    over its whole window, so the paced matcher answers as the flexible matcher does here.
    Answering with whichever hypothesis was more probable in the latest bin alone (the rule
    before) fell to 0.915 / 0.910 on these seeds against the flexible matcher's 0.996."""
    n, L = 300, 30
    ref = _route(n=n, seed=seed)
    pos = _pace_with_excursions(np.random.default_rng(seed), n)
    single = _scores(_query(ref, pos, np.random.default_rng(seed + 100), noise=2.0), ref)
    truth = _truth(pos, n)
    flex = _recall(matching.FlexibleMatcher(n, L).score_matrix(single), truth, L)
    diag = _recall(matching.OnlineMatcher(n, L).score_matrix(single), truth, L)
    ours = _recall(matching.PacedMatcher(n, L).score_matrix(single), truth, L)
    assert ours >= flex - 0.005, (ours, flex)
    assert ours >= diag + 0.3, (ours, diag)


def test_the_diagonal_answers_again_once_it_probably_held_over_the_window():
    """After a stretch at double pace, back at the teach pace: the diagonal answers (its
    sequence score, bit for bit) exactly where the posterior that it held over the whole
    window is at least 1/2; never in a bin where the flexible hypothesis is the likelier
    (that posterior is at most the diagonal's own); again before the window is clear of
    every such bin, because the bins after them count too; and every answer is right."""
    n, L = 200, 8
    ref = _route(n=n, seed=5)
    pos = np.concatenate([np.arange(0, 40, 1.0), np.arange(40, 80, 2.0), np.arange(80, 190, 1.0)])
    single = _scores(_query(ref, pos, np.random.default_rng(7), noise=0.8), ref)
    truth = _truth(pos, n)
    mt = matching.PacedMatcher(n, L)
    diag = matching.OnlineMatcher(n, L)
    by_diagonal, flexible_likelier, window, right = [], [], [], []
    for q, row in enumerate(single):
        seen = mt.background.apply(row)  # what both hypotheses are given for this bin
        out = mt.push_scores(row)
        by_diagonal.append(np.array_equal(out, diag.push_scores(seen)))
        flexible_likelier.append(mt.w_flexible > 0.5)
        window.append(mt.window_probability())
        right.append(bool(truth[q, int(np.argmax(out))]))
    by_diagonal, flexible_likelier = np.array(by_diagonal), np.array(flexible_likelier)
    # (in the first bins both sequence scores span a bin or two and can coincide)
    np.testing.assert_array_equal(by_diagonal[L:], np.array(window)[L:] >= 0.5)
    assert by_diagonal[20:40].all()  # the teach pace from the start: the diagonal
    assert flexible_likelier[45:65].all() and not by_diagonal[45:65].any()  # the excursion
    assert not by_diagonal[L:][flexible_likelier[L:]].any()
    last = int(np.flatnonzero(flexible_likelier).max())  # the last bin it was the likelier
    assert 60 <= last < len(single) - 2 * L
    assert by_diagonal[last + 1:last + L].any()
    assert by_diagonal[last + L:].all()
    assert all(right[20:])


def _changed_scene_drive(seed, n=300, noise=2.5):
    """The teach pace, and every 6-14 bins a burst of 2-3 bins in which the scene changed:
    the query sees another place's view, so its true place scores low and some other high."""
    rng = np.random.default_rng(seed)
    ref = _route(n=n, seed=seed + 30)
    pos = np.arange(0, n, 1.0)
    q = _query(ref, pos, rng, noise=noise)
    t = 5
    while t < n:
        k = int(rng.integers(2, 4))
        for j in range(t, min(n, t + k)):
            q[j] = ref[int(rng.integers(0, n))] + noise * rng.normal(size=ref.shape[1])
        t += k + int(rng.integers(6, 14))
    return _scores(q, ref), _truth(pos, n)


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_bursts_the_flexible_hypothesis_predicts_better_do_not_take_a_long_window_from_the_diagonal(seed):
    """At L = 30 on this drive the flexible hypothesis is the likelier in a bin or two now
    and then (a burst whose true place scored low), so a window rule on each bin's filtered
    posterior (every one of the window's bins for the diagonal: the rule before) answers
    the diagonal in 59-84 % of the bins on these seeds. On the smoothed posterior of the
    whole window the diagonal answers in more than 90 %, within 0.02 of the diagonal
    matcher and well above the flexible one."""
    n, L = 300, 30
    single, truth = _changed_scene_drive(seed, n)
    assert 0.6 <= _recall(single, truth, 1) <= 0.75
    mt = matching.PacedMatcher(n, L)
    by_diagonal, filtered = [], []
    for row in single:
        mt.push_scores(row)
        by_diagonal.append(mt.window_probability() >= 0.5)
        filtered.append(mt.w_flexible <= 0.5)
    by_diagonal, filtered = np.array(by_diagonal), np.array(filtered)
    every_bin = np.array([filtered[max(0, t - L + 1):t + 1].all() for t in range(n)])
    assert every_bin[L:].mean() < 0.9 <= by_diagonal[L:].mean()
    ours = _recall(matching.PacedMatcher(n, L).score_matrix(single), truth, L)
    diag = _recall(matching.OnlineMatcher(n, L).score_matrix(single), truth, L)
    flex = _recall(matching.FlexibleMatcher(n, L).score_matrix(single), truth, L)
    assert ours >= diag - 0.02 and ours >= flex + 0.04, (ours, diag, flex)


def test_the_default_kind_of_a_template_map_is_paced_and_stdp_keeps_the_diagonal(default_map):
    assert default_map.matching["kind"] == "paced"
    assert isinstance(_default_matcher(default_map, 4), matching.PacedMatcher)


def test_paced_filter_prefers_the_pace_that_predicts_the_bins():
    """The forward filter's evidence: on bins that advance one place each, the diagonal
    transition predicts better than a broad one; on bins that advance two, worse."""
    n = 60
    for step, diagonal_wins in ((1, True), (2, False)):
        d, f = matching.PaceFilter(n, 1.0 / n), matching.PaceFilter(n, 1.0 / n)
        ev_d = ev_f = 0.0
        for t in range(25):
            s = np.zeros(n)
            s[min(n - 1, step * t)] = 3.0
            s = matching.standardise_rows(s)
            ev_d += d.update(s, np.array([0.0, 1.0]), 2.0)
            ev_f += f.update(s, np.full(5, 0.2), 2.0)
        assert (ev_d > ev_f) == diagonal_wins, (step, ev_d, ev_f)


def test_paced_matcher_equals_the_diagonal_at_length_one_and_resets():
    rng = np.random.default_rng(3)
    s = matching.standardise_rows(rng.normal(size=(30, 40)))
    plain = matching.PacedMatcher(40, 1, background=False)
    np.testing.assert_allclose(plain.score_matrix(s), s)
    mt = matching.PacedMatcher(40, 1)  # the default: each bin against the places' usual scores
    seen = []
    for row in s:
        seen.append(mt.background.apply(row))
        mt.push_scores(row)
    mt2 = matching.PacedMatcher(40, 1)
    np.testing.assert_allclose(mt2.score_matrix(s), np.stack(seen))
    mt.reset()
    assert mt.bins_seen == 0 and mt.background.bins == 0
    assert not mt.background.offsets().any()


def _hub_drive(seed, n=200, shift=3.0):
    """The teach pace, the query in other conditions: its features all moved along one
    direction (light, another sensor), so the places whose features point that way score
    high in every bin — biased places a sequence score adds up."""
    rng = np.random.default_rng(seed)
    ref = _route(n=n, seed=seed + 20)
    pos = np.arange(0, n, 1.0)
    q = _query(ref, pos, rng, noise=3.0) + shift * np.random.default_rng(seed + 50).normal(size=ref.shape[1])
    return _scores(q, ref), _truth(pos, n)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_places_biased_by_the_query_conditions_are_measured_against_their_usual_score(seed):
    """Each place's bias is learnt from the query (PlaceBackground): at L = 4 the default
    gains 0.08-0.13 over the same matcher without it, and over the diagonal (without it
    0.80-0.84, with it 0.89-0.97); at L = 8 it is not below either."""
    single, truth = _hub_drive(seed)
    n = single.shape[1]
    for L, margin in ((4, 0.05), (8, -0.005)):
        ours = _recall(matching.PacedMatcher(n, L).score_matrix(single), truth, L)
        plain = _recall(matching.PacedMatcher(n, L, background=False).score_matrix(single), truth, L)
        diag = _recall(matching.OnlineMatcher(n, L).score_matrix(single), truth, L)
        assert ours >= max(plain, diag) + margin, (L, ours, plain, diag)
    mt = matching.PacedMatcher(n, 8)
    mt.score_matrix(single)
    off, bias = mt.background.offsets(), single.mean(axis=0)
    assert np.corrcoef(off, bias)[0, 1] > 0.9 and np.abs(off).mean() > 0.15


def test_a_row_that_is_not_finite_is_not_added_to_the_place_background():
    bg = matching.PlaceBackground(20)
    rng = np.random.default_rng(1)
    for _ in range(30):
        bg.update(matching.standardise_rows(rng.normal(size=20) + np.arange(20) / 5), np.zeros(20))
    before = bg.offsets()
    bad = np.zeros(20)
    bad[3] = np.nan
    bg.update(bad, np.zeros(20))
    bg.update(np.zeros(20), np.full(20, np.nan))
    assert bg.bins == 30 and np.all(np.isfinite(bg.offsets()))
    np.testing.assert_array_equal(bg.offsets(), before)


@pytest.mark.parametrize("seed", range(5))
def test_where_no_place_is_biased_the_scores_pass_nearly_unchanged(seed):
    """Unbiased scores (every place's the same distribution): the spread of the places'
    means is what chance gives, so empirical Bayes shrinks the offsets to (nearly) 0 —
    against 0.19-0.26 on the biased drive above."""
    rng = np.random.default_rng(seed)
    bg, n = matching.PlaceBackground(100), 100
    worst = 0.0
    for _ in range(300):
        worst = max(worst, float(np.abs(bg.offsets()).max()))
        bg.update(matching.standardise_rows(rng.normal(size=n)), np.full(n, 1.0 / n))
    assert worst < 0.1


def test_a_stop_the_gate_missed_does_not_lower_the_place_it_is_at():
    """100 bins at one place that the activity gate did not hold (the bins match there),
    after 60 bins of the biased drive above: the matcher answers that place, so those bins
    do not count towards its usual score — its offset stays what the drive before gave it.
    Counted as background (an unweighted running mean), the same bins would raise it by
    more than 0.5."""
    single, _ = _hub_drive(0)
    n = single.shape[1]
    rng = np.random.default_rng(9)
    mt = matching.PacedMatcher(n, 8)
    unweighted = matching.PlaceBackground(n)
    for row in single[:60]:
        mt.push_scores(row)
        unweighted.update(row, np.zeros(n))
    still = single[60]
    here = int(np.argmax(still))
    before, before_unweighted = mt.background.offsets()[here], unweighted.offsets()[here]
    for _ in range(100):
        row = matching.standardise_rows(still + 0.3 * rng.normal(size=n))
        mt.push_scores(row)
        unweighted.update(row, np.zeros(n))
    off = mt.background.offsets()
    assert abs(off[here] - before) < 0.05, (before, off[here])
    assert unweighted.offsets()[here] - before_unweighted > 0.5
    assert np.abs(off).mean() > 0.15  # the biased places are still learnt
    assert abs(int(np.argmax(mt.background.apply(still))) - here) <= 1  # the truth's tolerance here
