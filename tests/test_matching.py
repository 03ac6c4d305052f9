"""SAD baseline, score normalisation and the offline / online sequence matchers."""
from __future__ import annotations

import numpy as np
import pytest

from lensd.core.matching import (
    Match,
    OnlineMatcher,
    place_scores,
    sad_distance,
    sequence_match,
    standardise_rows,
)

# ----- SAD ----------------------------------------------------------------------------


def test_sad_distance_equals_a_brute_force_loop():
    rng = np.random.default_rng(0)
    q = rng.integers(0, 256, (7, 3, 4)).astype(np.uint8)  # frames, not flat vectors
    r = rng.integers(0, 256, (5, 3, 4)).astype(np.uint8)
    want = np.zeros((7, 5))
    for i in range(7):
        for j in range(5):
            want[i, j] = sum(abs(int(a) - int(b)) for a, b in zip(q[i].ravel(), r[j].ravel()))
    got = sad_distance(q, r)
    assert got.shape == (7, 5) and got.dtype == np.float64
    np.testing.assert_array_equal(got, want)  # no uint8 wrap-around, exact


def test_sad_distance_zero_on_identical_frames():
    rng = np.random.default_rng(1)
    f = rng.random((4, 49))
    d = sad_distance(f, f)
    np.testing.assert_array_equal(np.diag(d), 0)
    assert (d[~np.eye(4, dtype=bool)] > 0).all()


def test_sad_distance_rejects_pixel_count_mismatch():
    with pytest.raises(ValueError, match="pixels"):
        sad_distance(np.zeros((2, 49)), np.zeros((3, 50)))


# ----- normalisation ---------------------------------------------------------------------


def test_standardise_rows_zero_spread_rows_become_zeros():
    s = np.array([[3.0, 3.0, 3.0], [0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    z = standardise_rows(s)
    np.testing.assert_array_equal(z[:2], 0.0)
    assert np.isfinite(z).all()
    assert z[2].mean() == pytest.approx(0.0)
    assert z[2].std() == pytest.approx(1.0)
    np.testing.assert_allclose(z[2], [-np.sqrt(1.5), 0.0, np.sqrt(1.5)])


def test_standardise_rows_preserves_row_order():
    rng = np.random.default_rng(2)
    s = rng.normal(5, 3, (6, 9))
    z = standardise_rows(s)
    np.testing.assert_array_equal(np.argsort(z, axis=1), np.argsort(s, axis=1))
    np.testing.assert_allclose(z.mean(axis=1), 0, atol=1e-12)
    np.testing.assert_allclose(z.std(axis=1), 1)


def test_place_scores_one_bin_and_many():
    c = np.array([[0.0, 4.0, 2.0], [5.0, 5.0, 5.0]])
    np.testing.assert_allclose(place_scores(c[0]), standardise_rows(c[:1])[0])
    np.testing.assert_array_equal(place_scores(c)[1], 0.0)  # no spread: votes for nobody


def _hub_data(n=12, seed=3):
    """Responses where neuron 0 fires hard for everything; neuron j fires for place j."""
    rng = np.random.default_rng(seed)

    def resp():
        r = rng.uniform(0, 2, (n, n))
        r[np.arange(n), np.arange(n)] += 10.0
        r[:, 0] = 100.0 + rng.uniform(-3, 3, n)  # the hub
        return r

    return resp(), resp()  # (mapping traverse, query traverse)


def test_calibration_removes_a_hub_neuron():
    ref, qry = _hub_data()
    n = len(ref)
    raw = place_scores(qry)
    assert (raw.argmax(axis=1) == 0).all()  # uncalibrated: the hub wins every query
    cal = place_scores(qry, ref.mean(axis=0), ref.std(axis=0))
    np.testing.assert_array_equal(cal.argmax(axis=1), np.arange(n))


def test_place_scores_mean_only_calibration():
    counts = np.array([[10.0, 1.0, 2.0]])
    mean = np.array([10.0, 0.0, 0.0])
    assert place_scores(counts, mean).argmax() == 2  # 10 - 10 < 2 - 0


# ----- offline sequence matching -----------------------------------------------------------


def test_sequence_match_hand_example():
    s = np.arange(12, dtype=float).reshape(3, 4)
    got = sequence_match(s, 2)
    want = np.array([[s[0, 0] + s[1, 1], s[0, 1] + s[1, 2], s[0, 2] + s[1, 3]],
                     [s[1, 0] + s[2, 1], s[1, 1] + s[2, 2], s[1, 2] + s[2, 3]]]) / 2
    np.testing.assert_allclose(got, want)
    np.testing.assert_array_equal(sequence_match(s, 1), s)


@pytest.mark.parametrize("length", [1, 5, 10])
def test_sequence_match_recovers_a_noisy_diagonal(length):
    rng = np.random.default_rng(length)
    q, r, offset = 40, 50, 3  # query i was taken at reference i + offset
    s = rng.normal(0, 1, (q, r))
    s[np.arange(q), np.arange(q) + offset] += 1.5  # weak single-bin evidence
    seq = sequence_match(s, length)
    assert seq.shape == (q - length + 1, r - length + 1)
    # row i is query i + L - 1, column j is reference j + L - 1 (end-aligned)
    want = np.arange(len(seq)) + offset
    hit = (seq.argmax(axis=1) == want).mean()
    single = (s.argmax(axis=1) == np.arange(q) + offset).mean()
    assert single < 0.5  # one bin alone mostly fails ...
    if length == 1:
        assert hit == single
    else:  # ... a sequence recovers the diagonal
        assert hit >= 0.9
    if length == 10:
        assert hit == 1.0


@pytest.mark.parametrize("length", [0, -1, 6])
def test_sequence_match_rejects_bad_lengths(length):
    with pytest.raises(ValueError):
        sequence_match(np.zeros((5, 8)), length)


# ----- online matcher -----------------------------------------------------------------


def _brute_online(s: np.ndarray, length: int) -> np.ndarray:
    """What the online matcher promises: mean over the bins seen, missing bins as 0."""
    q, r = s.shape
    out = np.zeros((q, r))
    for i in range(q):
        n = min(i + 1, length)
        for j in range(r):
            out[i, j] = sum(s[i - k, j - k] for k in range(n) if j - k >= 0) / n
    return out


@pytest.mark.parametrize("shape", [(15, 12), (9, 20)])
def test_online_equals_offline_on_the_valid_region(shape):
    rng = np.random.default_rng(5)
    length = 4
    s = rng.normal(size=shape)
    online = OnlineMatcher(shape[1], length).score_matrix(s)
    assert online.shape == shape
    offline = sequence_match(s, length)
    np.testing.assert_allclose(online[length - 1 :, length - 1 :], offline, rtol=0, atol=1e-12)


def test_online_warm_up_and_map_start_follow_the_documented_rule():
    rng = np.random.default_rng(6)
    s = rng.normal(size=(10, 7))
    online = OnlineMatcher(7, 4).score_matrix(s)
    np.testing.assert_allclose(online, _brute_online(s, 4), atol=1e-12)


def test_online_length_longer_than_the_map():
    rng = np.random.default_rng(7)
    s = rng.normal(size=(8, 3))
    np.testing.assert_allclose(OnlineMatcher(3, 5).score_matrix(s), _brute_online(s, 5), atol=1e-12)


def test_warming_up_for_the_first_l_minus_1_bins():
    length = 5
    m = OnlineMatcher(8, length)
    rng = np.random.default_rng(8)
    flags, bins = [], []
    for _ in range(length + 2):
        res = m.push(rng.normal(size=8))
        assert isinstance(res, Match)
        flags.append(res.warming_up)
        bins.append(res.bins)
    assert flags == [True] * (length - 1) + [False] * 3
    assert bins == [1, 2, 3, 4, 5, 5, 5]
    assert m.bins_seen == length + 2


def test_margin_and_top_k():
    m = OnlineMatcher(8, 1, top_k=3, exclusion=2)
    res = m.push(np.array([0.0, 5.0, 4.9, 1.0, 3.0, 0.5, 0.0, 0.0]))
    assert res.place == 1
    assert res.score == 5.0
    # the runner-up is the best place more than 2 places away from 1: place 4 (3.0)
    assert res.margin == pytest.approx(2.0)
    assert res.top_k == [(1, 5.0), (2, 4.9), (4, 3.0)]


def test_top_k_is_sorted_and_clipped_to_the_places():
    rng = np.random.default_rng(9)
    m = OnlineMatcher(4, 3, top_k=10)
    for _ in range(5):
        res = m.push(rng.normal(size=4))
        assert len(res.top_k) == 4
        vals = [v for _, v in res.top_k]
        assert vals == sorted(vals, reverse=True)
        assert res.top_k[0] == (res.place, res.score)
        assert res.margin >= 0


def test_margin_zero_when_every_place_is_in_the_exclusion_zone():
    res = OnlineMatcher(3, 1, exclusion=5).push(np.array([1.0, 2.0, 0.0]))
    assert res.place == 1 and res.margin == 0.0


def test_reset_clears():
    rng = np.random.default_rng(10)
    a = rng.normal(size=(6, 5))
    m = OnlineMatcher(5, 3)
    for row in a:
        m.push(row)
    m.reset()
    assert m.bins_seen == 0
    fresh = OnlineMatcher(5, 3)
    b = rng.normal(size=5)
    np.testing.assert_array_equal(m.push_scores(b), fresh.push_scores(b))
    assert m.push(b).warming_up


def test_score_matrix_starts_from_scratch():
    rng = np.random.default_rng(11)
    s = rng.normal(size=(6, 5))
    m = OnlineMatcher(5, 3)
    m.push(rng.normal(size=5) * 100)  # left-over state must not leak into score_matrix
    np.testing.assert_allclose(m.score_matrix(s), OnlineMatcher(5, 3).score_matrix(s))


def test_online_matcher_rejects_bad_input():
    with pytest.raises(ValueError):
        OnlineMatcher(0, 3)
    with pytest.raises(ValueError):
        OnlineMatcher(5, 0)
    with pytest.raises(ValueError):
        OnlineMatcher(5, 3).push_scores(np.zeros(4))
