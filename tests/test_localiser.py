"""The localiser without zenoh: map validation for use, estimates, and accuracy on a route."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lensd.config import MatcherConfig
from lensd.core import metrics
from lensd.core.chip import SoftSpeck
from lensd.core.frontend import FrontEnd
from lensd.daemon.localiser import MAX_SEQUENCE_LENGTH, Localiser, prepare_map
from lensd.io import mapfile, synth
from lensd.io.mapfile import MapError, Place
from lensd.maps.demo import train_route_map

CFG = MatcherConfig()


def _bytes(m) -> bytes:
    return mapfile.dumps(m)


def test_a_valid_map_prepares_with_summary_info_and_matcher(small_map):
    lm = prepare_map(_bytes(small_map), "/maps/a.lensmap", CFG)
    assert lm.map_id == small_map.map_id
    assert lm.summary["source"] == "/maps/a.lensmap"  # where it came from, as documented
    assert lm.summary["sequence_length"] == 4 == lm.matcher.length
    assert lm.info["trained_from"] == "test" and lm.info["map_id"] == lm.map_id
    assert "origin" not in lm.summary


def _with(m, **matching):
    return dataclasses.replace(m, matching=dict(m.matching, **matching))


@pytest.mark.parametrize("value", ["x", -1, 0, -(2**63), MAX_SEQUENCE_LENGTH + 1, 2.5, True])
def test_a_bad_sequence_length_is_refused_with_the_reason(small_map, value):
    with pytest.raises(MapError, match="sequence_length"):
        prepare_map(_bytes(_with(small_map, sequence_length=value)), "x", CFG)


def test_the_configured_sequence_length_overrides_a_bad_one_in_the_map(small_map):
    lm = prepare_map(_bytes(_with(small_map, sequence_length="x")), "x", MatcherConfig(sequence_length=7))
    assert lm.matcher.length == 7


@pytest.mark.parametrize("value", [-1, "3", 2.0])
def test_a_bad_min_spikes_is_refused(small_map, value):
    with pytest.raises(MapError, match="min_spikes"):
        prepare_map(_bytes(_with(small_map, min_spikes=value)), "x", CFG)


def test_thresholds_that_would_fire_without_end_are_refused(small_map):
    chip = dataclasses.replace(small_map.chip, thr_out=np.zeros_like(small_map.chip.thr_out))
    with pytest.raises(MapError, match="thresholds must be >= 1"):
        prepare_map(_bytes(dataclasses.replace(small_map, chip=chip)), "x", CFG)


def test_a_name_too_long_for_a_message_is_refused(small_map):
    places = list(small_map.places)
    places[2] = Place(2, name="n" * 5000)
    with pytest.raises(MapError, match="name of 5000 characters"):
        prepare_map(_bytes(dataclasses.replace(small_map, places=places)), "x", CFG)


def test_metadata_too_large_to_publish_is_refused(small_map):
    big = dataclasses.replace(small_map, training=dict(small_map.training, note="z" * 70_000))
    with pytest.raises(MapError, match="unsendable"):
        prepare_map(_bytes(big), "x", CFG)


def test_a_huge_sensor_is_refused_before_any_allocation(small_map):
    pre = dataclasses.replace(small_map.preprocessing, sensor_size=(100_000, 100_000))
    with pytest.raises(MapError, match="larger than any supported sensor"):
        prepare_map(_bytes(dataclasses.replace(small_map, preprocessing=pre)), "x", CFG)


def test_an_integer_msgpack_cannot_carry_is_refused(small_map):
    big = dataclasses.replace(small_map, training=dict(small_map.training, huge=2**70))
    with pytest.raises(MapError):
        prepare_map(_bytes(big), "x", CFG)


def test_garbage_is_a_map_error(small_map):
    with pytest.raises(MapError):
        prepare_map(b"LENSMAP\x00garbage", "x", CFG)


def _spikes(places_and_times):
    from lensd.core.chip import SPIKE_DTYPE

    a = np.zeros(len(places_and_times), SPIKE_DTYPE)
    for i, (p, t) in enumerate(places_and_times):
        a[i] = (t, p)
    return a


def test_warm_up_and_no_estimate_carry_no_place(small_map):
    loc = Localiser(MatcherConfig(min_spikes=3))
    loc.swap(prepare_map(_bytes(small_map), "x", MatcherConfig(min_spikes=3)))
    quiet = loc.close_bin(_spikes([(1, 10)]), 0, 1_000_000, bin_index=0)
    assert quiet.status == "no_estimate" and quiet.place is None and quiet.top_k == ()
    busy = [(p, 100 + p) for p in (1, 1, 2, 3, 1)]
    warm = loc.close_bin(_spikes([(p, 1_000_000 + t) for p, t in busy]), 1_000_000, 1_000_000, bin_index=1)
    assert warm.status == "warming_up" and warm.warmup
    assert warm.place is None and warm.score is None and warm.top_k == () and warm.name is None
    assert warm.candidate is not None  # still available to a pose track
    for b in range(2, 6):
        est = loc.close_bin(_spikes([(p, b * 1_000_000 + t) for p, t in busy]), b * 1_000_000, 1_000_000, bin_index=b)
    assert est.status == "ok" and est.place is not None and len(est.top_k) == 5
    assert est.name == small_map.places[est.place].name
    body = est.body()
    assert body["place"] == est.place and body["map_id"] == small_map.map_id


def test_a_swap_starts_the_sequence_afresh(small_map):
    loc = Localiser(CFG)
    first = prepare_map(_bytes(small_map), "a", CFG)
    assert loc.swap(first) is None
    loc.close_bin(_spikes([(0, 5)]), 0, 1_000_000, bin_index=0)
    second = prepare_map(_bytes(small_map), "b", CFG)
    assert loc.swap(second) is first
    est = loc.close_bin(_spikes([(0, 1_000_005)]), 1_000_000, 1_000_000, bin_index=1)
    assert est.bins_seen == 1


def test_a_device_restart_forgets_the_sequence_but_keeps_the_place_background(small_map):
    """Localiser.reset (the device came back, the robot was moved): the paced matcher starts
    its sequence afresh but keeps each place's usual score (a property of the neurons and the
    world); a swap to another map starts both afresh."""
    cfg = MatcherConfig(kind="paced")
    loc = Localiser(cfg)
    loc.swap(prepare_map(_bytes(small_map), "a", cfg))
    mt = loc.loaded.matcher
    rng = np.random.default_rng(0)
    for b in range(12):
        spikes = [(int(p), b * 1_000_000 + 10 * i) for i, p in enumerate(rng.integers(0, len(small_map.places), 40))]
        loc.close_bin(_spikes(spikes), b * 1_000_000, 1_000_000, bin_index=b)
    learnt = mt.background.bins
    offsets = mt.background.offsets()
    assert learnt > 0 and mt.bins_seen > 0
    loc.reset()
    assert mt.bins_seen == 0 and mt.background.bins == learnt
    np.testing.assert_array_equal(mt.background.offsets(), offsets)
    loc.swap(prepare_map(_bytes(small_map), "b", cfg))
    assert loc.loaded.matcher.background.bins == 0


@pytest.fixture(scope="module")
def short_route():
    pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=60.0))
    return pair, train_route_map(pair, sequence_length=4)


def test_the_localiser_finds_places_on_the_synthetic_route(short_route):
    """Query events through the software Speck, bins through the Localiser: recall well
    above chance (the accuracy check the daemon's own path had no test for)."""
    pair, m = short_route
    loc = Localiser(CFG)
    loc.swap(prepare_map(mapfile.dumps(m), "route", CFG))
    front = FrontEnd.from_preprocessing(m.preprocessing)
    ev = pair.query.events
    t, idx = front(ev)
    t = t - (int(ev["t"][0]) // 1_000_000) * 1_000_000
    spikes = SoftSpeck(m.chip).feed(t, idx)
    n_q, n_r = pair.ground_truth.shape
    hit = []
    for b in range(n_q):
        sel = spikes[(spikes["t"] >= b * 1_000_000) & (spikes["t"] < (b + 1) * 1_000_000)]
        est = loc.close_bin(sel, b * 1_000_000, 1_000_000, bin_index=b)
        if est.status == "ok":
            truth = metrics.tolerance_truth(pair.ground_truth, 2)
            hit.append(bool(truth[b, est.place]))
    chance = 5 / n_r
    assert len(hit) >= n_q - 10
    recall = float(np.mean(hit))
    print(f"Recall@1 {recall:.3f} chance {chance:.3f}")
    assert recall > max(0.3, 3 * chance), f"Recall@1 {recall:.2f} (chance {chance:.2f})"


def test_a_map_without_a_sequence_length_runs_at_the_one_default_everywhere(small_map):
    """issue 19: such a map ran at L = 4 in the daemon and L = 10 in `lensd eval`."""
    from lensd.core.matching import DEFAULT_SEQUENCE_LENGTH, matcher_for_map

    bare = dataclasses.replace(small_map, matching={k: v for k, v in small_map.matching.items() if k != "sequence_length"})
    assert bare.sequence_length == DEFAULT_SEQUENCE_LENGTH
    assert prepare_map(_bytes(bare), "x", CFG).matcher.length == DEFAULT_SEQUENCE_LENGTH  # the daemon
    assert matcher_for_map(bare).length == DEFAULT_SEQUENCE_LENGTH  # lensd.core.matching (eval, teach)
    assert small_map.sequence_length == 4  # a stored one wins
