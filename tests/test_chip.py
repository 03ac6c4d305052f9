"""Speck2f numerics: quantisation, batched integer inference, the software Speck, chip fit."""
from __future__ import annotations

import numpy as np
import pytest

from lensd.core.chip import (
    INT8,
    INT16,
    SPECK2F_CORES,
    SPIKE_DTYPE,
    ChipNetwork,
    LayerSpec,
    SoftSpeck,
    check_fit,
    check_network_fit,
    count_spikes,
    quantize,
    run_frames,
    spread_counts,
)
from lensd.core.network import LensNetwork
from lensd.io.mapfile import Preprocessing
from lensd.maps import pipeline

KI = 1024


def tiny(w_feat, w_out, thr_feat, thr_out, vmin_feat=None, vmin_out=None, leak_feat=0, leak_out=0) -> ChipNetwork:
    """A chip network from nested lists; vmin defaults to minus the threshold."""
    tf = np.asarray(thr_feat, np.int16)
    to = np.asarray(thr_out, np.int16)
    return ChipNetwork(
        w_feat=np.asarray(w_feat, np.int8),
        w_out=np.asarray(w_out, np.int8),
        thr_feat=tf,
        thr_out=to,
        vmin_feat=int(-tf.max()) if vmin_feat is None else vmin_feat,
        vmin_out=int(-to.max()) if vmin_out is None else vmin_out,
        leak_feat=leak_feat,
        leak_out=leak_out,
    )


# ----- quantize ---------------------------------------------------------------------------


def test_quantize_ranges_and_dtypes(toy_map, toy_places):
    ch = quantize(toy_map.network, toy_places[0])
    assert ch.w_feat.dtype == np.int8 and ch.w_out.dtype == np.int8
    assert ch.thr_feat.dtype == np.int16 and ch.thr_out.dtype == np.int16
    assert ch.shape == toy_map.network.shape
    for w in (ch.w_feat, ch.w_out):
        assert INT8[0] <= w.min() and w.max() <= INT8[1]
        assert np.abs(w.astype(int)).max() == 127  # the scale uses the full 8 bits
    for t in (ch.thr_feat, ch.thr_out):
        assert (t >= 1).all() and (t.astype(int) <= INT16[1]).all()
    assert INT16[0] <= ch.vmin_feat < 0 and INT16[0] <= ch.vmin_out < 0


def test_quantize_scales_reproduce_the_float_weights(toy_map):
    net = toy_map.network
    ch = quantize(net)
    for w, q, s in ((net.w_feat, ch.w_feat, ch.scale_feat), (net.w_out, ch.w_out, ch.scale_out)):
        assert s > 0
        assert np.abs(q.astype(np.float64) * s - w).max() <= s / 2 + 1e-9


def test_quantize_hits_the_spike_target(toy_places, toy_map):
    ch = quantize(toy_map.network, toy_places[0], target_feat_spikes=50, target_out_spikes=50)
    top = run_frames(ch, toy_places[0].astype(np.int64)).max()
    assert 20 <= top <= 80  # the busiest place neuron fires about 50 times per bin


def test_float_and_chip_responses_are_strongly_correlated(toy_map, toy_places):
    q = toy_places[1]
    f = pipeline.responses(toy_map, q, "float")
    c = pipeline.responses(toy_map, q, "chip")
    assert f.shape == c.shape == (40, 40)
    r = np.corrcoef(f.ravel(), c.ravel())[0, 1]
    assert r > 0.9, f"Pearson r {r:.3f}"


# ----- spread_counts ---------------------------------------------------------------------------


@pytest.mark.parametrize("steps", [1, 7, 16, 256])
def test_spread_counts_exact_and_at_most_one_per_step(steps):
    c = np.arange(0, steps + 1)[None, :]  # every count 0..T
    s = spread_counts(c, steps)
    assert s.shape == (steps, 1, steps + 1)
    np.testing.assert_array_equal(s.sum(axis=0), c)
    assert s.min() >= 0 and s.max() <= 1


def test_spread_counts_more_events_than_steps_pile_up():
    c = np.array([[10, 25]])
    s = spread_counts(c, 8)
    np.testing.assert_array_equal(s.sum(axis=0), c)
    assert (s[:, 0, 0] >= 1).all() and (s[:, 0, 0] <= 2).all()  # evenly: 1 or 2 per step
    assert (s[:, 0, 1] >= 3).all() and (s[:, 0, 1] <= 4).all()


def test_spread_counts_is_even():
    s = spread_counts(np.array([[4]]), 8)[:, 0, 0]
    np.testing.assert_array_equal(s, [0, 1, 0, 1, 0, 1, 0, 1])


# ----- run_frames on hand-made networks ----------------------------------------------------------


def test_run_frames_one_input_one_feature_one_place():
    # 10 events x w 3 = 30 into a threshold of 5: 6 feature spikes; 6 x w 4 = 24 into a
    # threshold of 7: 3 place spikes (3 left over).
    ch = tiny([[3]], [[4]], [5], [7])
    np.testing.assert_array_equal(run_frames(ch, np.array([[10]]), steps=20), [[3]])
    # three bins of 20, 0, 10 events: 60 -> 12 feature spikes -> 48 -> 6 place spikes
    # (6 left over); nothing; 30 -> 6 -> 24 more: from 0, 3 place spikes ...
    bins = np.array([[20], [0], [10]])
    np.testing.assert_array_equal(run_frames(ch, bins, steps=20, carry=False), [[6], [0], [3]])
    # ... or, with the state carried over as on the chip, 6 + 24 = 30 -> 4
    np.testing.assert_array_equal(run_frames(ch, bins, steps=20), [[6], [0], [4]])


def test_run_frames_negative_weight_never_fires():
    ch = tiny([[-3]], [[4]], [5], [7])
    np.testing.assert_array_equal(run_frames(ch, np.array([[20]]), steps=20), [[0]])


def test_run_frames_lower_bound_of_the_state():
    # input 0 (w +5) on odd steps (4 events in 8), input 1 (w -3) every step (8 in 8);
    # threshold 1. Even steps: -3, odd steps: +2.
    #  vmin -1: -1, (-1+2=1 spike ->0), -1, spike, -1, spike, -1, spike -> 4 spikes
    #  vmin -3: -3, -1, -3 (clamped from -4), -1, ... -> never reaches 1 -> 0 spikes
    counts = np.array([[4, 8]])
    loose = tiny([[5, -3]], [[1]], [1], [1], vmin_feat=-1)
    tight = tiny([[5, -3]], [[1]], [1], [1], vmin_feat=-3)
    np.testing.assert_array_equal(run_frames(loose, counts, steps=8), [[4]])
    np.testing.assert_array_equal(run_frames(tight, counts, steps=8), [[0]])


def test_run_frames_two_places():
    # feature spikes 6 (as above); place 0: w 4, thr 7 -> 3; place 1: w -4 -> 0; place 2: w 7, thr 7 -> 6
    ch = tiny([[3]], [[4], [-4], [7]], [5], [7, 7, 7])
    np.testing.assert_array_equal(run_frames(ch, np.array([[10]]), steps=20), [[3, 0, 6]])


def _random_tiny(seed):
    rng = np.random.default_rng(seed)
    ch = tiny(rng.integers(-60, 100, (6, 4)), rng.integers(-60, 100, (3, 6)), [90] * 6, [80] * 3)
    return ch, rng.integers(0, 200, (5, 4))


def test_run_frames_without_carry_bins_are_independent():
    ch, counts = _random_tiny(0)
    batch = run_frames(ch, counts, carry=False)
    for i in range(5):
        np.testing.assert_array_equal(run_frames(ch, counts[i : i + 1]), batch[i : i + 1])
    assert batch.sum() > 0  # the network is not silent, so the comparison means something
    assert not np.array_equal(run_frames(ch, counts), batch)  # carrying the state matters


def _grid_events(counts: np.ndarray, steps: int, bin_us: int) -> tuple[np.ndarray, np.ndarray]:
    """The events run_frames imagines: spread_counts' spikes, each inside its time step."""
    spikes = spread_counts(counts, steps)  # (steps, N, I)
    step_us = bin_us // steps
    ts, ix = [], []
    for b in range(len(counts)):
        for k in range(steps):
            for i in np.nonzero(spikes[k, b])[0]:
                n = int(spikes[k, b, i])
                ts.append(np.full(n, b * bin_us + k * step_us + i))
                ix.append(np.full(n, i))
    t, i = np.concatenate(ts), np.concatenate(ix)
    order = np.argsort(t, kind="stable")
    return t[order], i[order]


@pytest.mark.parametrize("seed", range(3))
def test_run_frames_equals_softspeck_fed_the_same_steps(seed):
    """The frame path and the event path are one implementation of the chip's numerics."""
    ch, counts = _random_tiny(seed)
    steps, bin_us = 50, 1_000_000
    frames = run_frames(ch, counts, steps=steps)
    t, idx = _grid_events(counts, steps, bin_us)
    soft = count_spikes(SoftSpeck(ch, step_us=bin_us // steps).feed(t, idx), 3, 0, bin_us, len(counts))
    assert frames.sum() > 0
    np.testing.assert_array_equal(soft, frames)


def test_run_frames_rejects_the_wrong_input_count():
    ch = tiny([[3, 1]], [[4]], [5], [7])
    with pytest.raises(ValueError):
        run_frames(ch, np.array([[1, 2, 3]]))


# ----- SoftSpeck ----------------------------------------------------------------------------------


def test_softspeck_hand_computed_spikes():
    sp = SoftSpeck(tiny([[3]], [[4]], [5], [7]), step_us=10_000)
    # 10 events inside the first 10 ms step: 30 -> 6 feature spikes at once (several per
    # step), 24 -> 3 place spikes, output state 3 left over
    out = sp.feed(np.arange(10), np.zeros(10, int))
    assert out.dtype == SPIKE_DTYPE
    np.testing.assert_array_equal(out["place"], [0, 0, 0])
    np.testing.assert_array_equal(out["t"], [9_999] * 3)  # stamped at the end of the step
    assert sp.input_events == 10 and sp.output_spikes == 3


def test_softspeck_state_carries_across_feed_calls():
    sp = SoftSpeck(tiny([[3]], [[4]], [5], [7]), step_us=10_000)
    sp.feed(np.arange(10), np.zeros(10, int))  # leaves feature 0, output 3
    assert len(sp.feed(np.array([20_000]), np.array([0]))) == 0  # feature 3
    # feature 3 + 3 = 6 -> one spike (1 left); output 3 + 4 = 7 -> one place spike
    out = sp.feed(np.array([30_000]), np.array([0]))
    np.testing.assert_array_equal(out["place"], [0])
    np.testing.assert_array_equal(out["t"], [39_999])
    assert sp.input_events == 12 and sp.output_spikes == 4


def test_softspeck_reset_clears():
    def history(sp):
        sp.feed(np.arange(10), np.zeros(10, int))  # feature 0, output 3
        sp.feed(np.array([20_000]), np.array([0]))  # feature 3, output 3

    ch = tiny([[3]], [[4]], [5], [7])
    stale = SoftSpeck(ch, step_us=10_000)
    history(stale)
    # with that state, two events (+6): feature 9 -> a spike, output 3 + 4 = 7 -> a spike
    assert len(stale.feed(np.array([40_000, 40_001]), np.array([0, 0]))) == 1
    sp = SoftSpeck(ch, step_us=10_000)
    history(sp)
    sp.reset()
    assert sp.input_events == 0 and sp.output_spikes == 0
    # fresh: 6 -> one feature spike, output 4 < 7: nothing
    assert len(sp.feed(np.array([40_000, 40_001]), np.array([0, 0]))) == 0


def test_softspeck_after_reset_equals_a_new_one():
    ch, counts = _random_tiny(2)
    t, idx = _bin_events(counts, 1_000_000)
    used = SoftSpeck(ch)
    used.feed(t, idx)
    used.reset()
    again = used.feed(t, idx)
    assert len(again) > 0
    np.testing.assert_array_equal(again, SoftSpeck(ch).feed(t, idx))


def test_softspeck_leak_reduces_a_subthreshold_state():
    # one event per call: +3 each into threshold 5. Without leak, the second one fires.
    def second_fires(leak: int, gap_steps: int) -> bool:
        ch = tiny([[3]], [[7]], [5], [7], leak_feat=leak)
        sp = SoftSpeck(ch, step_us=10_000, tick_us=10_000)  # one leak tick per step
        sp.feed(np.array([0]), np.array([0]))
        return len(sp.feed(np.array([gap_steps * 10_000]), np.array([0]))) > 0

    assert second_fires(leak=0, gap_steps=5)
    assert second_fires(leak=1, gap_steps=1)  # 3 - 1 + 3 = 5: still fires
    assert not second_fires(leak=1, gap_steps=2)  # 3 - 2 + 3 = 4: leaked below threshold
    assert not second_fires(leak=1, gap_steps=50)  # 3 leaked away: 0 + 3
    # the leak stops at 0: after a long gap two events (+6) still fire
    ch = tiny([[3]], [[7]], [5], [7], leak_feat=1)
    sp = SoftSpeck(ch, step_us=10_000, tick_us=10_000)
    sp.feed(np.array([0]), np.array([0]))
    assert len(sp.feed(np.array([500_000, 500_001]), np.array([0, 0]))) == 1


def test_softspeck_leak_does_not_touch_negative_state():
    # input 1 (w -2) takes the feature to -2; ten steps later two input-0 events (+6) give
    # 4 < 5: no spike. A leak pulling the negative state towards 0 would give 6: a spike.
    def fires(inhibit_first: bool) -> bool:
        ch = tiny([[3, -2]], [[7]], [5], [7], vmin_feat=-5, leak_feat=1)
        sp = SoftSpeck(ch, step_us=10_000, tick_us=10_000)
        if inhibit_first:
            sp.feed(np.array([0]), np.array([1]))
        return len(sp.feed(np.array([100_000, 100_001]), np.array([0, 0]))) > 0

    assert fires(inhibit_first=False)  # the control: 6 >= 5 fires
    assert not fires(inhibit_first=True)


def test_softspeck_rejects_bad_indices_and_handles_empty_input():
    sp = SoftSpeck(tiny([[3]], [[4]], [5], [7]))
    with pytest.raises(ValueError):
        sp.feed(np.array([0]), np.array([1]))
    with pytest.raises(ValueError):
        sp.feed(np.array([0]), np.array([-1]))
    empty = sp.feed(np.array([], np.int64), np.array([], np.int64))
    assert empty.dtype == SPIKE_DTYPE and len(empty) == 0


def test_count_spikes_bins():
    s = np.zeros(7, SPIKE_DTYPE)
    s["t"] = [500, 999, 1000, 1500, 2999, 3000, -1]
    s["place"] = [0, 2, 2, 2, 1, 0, 0]
    got = count_spikes(s, n_places=3, t0=0, bin_us=1000, n_bins=3)
    assert got.dtype == np.int32 and got.shape == (3, 3)
    np.testing.assert_array_equal(got, [[1, 0, 1], [0, 0, 2], [0, 1, 0]])  # t 3000 and -1 out
    shifted = count_spikes(s, 3, t0=500, bin_us=1000, n_bins=3)
    np.testing.assert_array_equal(shifted, [[1, 0, 2], [0, 0, 1], [1, 1, 0]])  # 3000 now in


def test_count_spikes_drops_unknown_places():
    s = np.zeros(2, SPIKE_DTYPE)
    s["place"] = [1, 5]
    np.testing.assert_array_equal(count_spikes(s, 2, 0, 1000, 1), [[0, 1]])


def _bin_events(counts: np.ndarray, bin_us: int) -> tuple[np.ndarray, np.ndarray]:
    """Rate-coded events: input i's c events of bin b spread evenly over the bin."""
    ts, ix = [], []
    for b, row in enumerate(counts):
        for i, c in enumerate(row):
            if c:
                ts.append(b * bin_us + ((np.arange(c) + 0.5) * bin_us / c).astype(np.int64))
                ix.append(np.full(c, i))
    t, i = np.concatenate(ts), np.concatenate(ix)
    order = np.argsort(t, kind="stable")
    return t[order], i[order]


@pytest.mark.parametrize("step_us", [10_000, None], ids=["10ms", "default-step"])
@pytest.mark.parametrize("seed", range(3))
def test_softspeck_counts_approximately_equal_run_frames(seed, step_us):
    """Same per-bin inputs, two simulations of the chip: close, not identical.

    run_frames puts each bin's events on its own grid of steps (:func:`spread_counts`);
    here the events arrive at their own times, c of them evenly through the bin, so many
    fall into a neighbouring step and a step's charge crosses a threshold a step earlier
    or later; near a bin edge that moves a spike into the next bin, and steps summing
    excitation and inhibition before the lower clamp see different sums. (An earlier
    run_frames also reset the state every bin and allowed one spike per step.) Each moves a
    few feature spikes per bin, and an output neuron feels each through an int8 weight of
    up to 127 against a threshold of ~100-250. Over 100 random networks of this kind the
    worst cases seen were, with the current run_frames (10 ms / 20 ms SoftSpeck steps):
    Pearson r 0.9992, relative L1 difference 3.1 %, total spike count 2.6 %, largest single
    difference 5.6 % of the full-scale count; with the earlier one: 0.997, 4.8 %, 3.2 %,
    12.6 %. The tolerances below sit above all of those, and below what a divergence
    between the two paths produces (one of them limited to one spike per step fails); the
    dynamics they share are pinned by the hand-computed tests above.
    """
    rng = np.random.default_rng(seed)
    inputs, features, places = 9, 12, 5
    net = LensNetwork(
        w_feat=rng.normal(0.1, 0.5, (features, inputs)).astype(np.float32),
        w_out=rng.normal(0.1, 0.5, (places, features)).astype(np.float32),
        thr_feat=np.ones(features, np.float32),
        thr_out=np.ones(places, np.float32),
    )
    counts = rng.integers(0, 120, (40, inputs))
    ch = quantize(net, counts)  # busiest place neuron ~200 spikes per bin
    frames = run_frames(ch, counts)
    bin_us = 1_000_000
    t, idx = _bin_events(counts, bin_us)
    sp = SoftSpeck(ch) if step_us is None else SoftSpeck(ch, step_us=step_us)
    soft = count_spikes(sp.feed(t, idx), places, 0, bin_us, len(counts))
    assert frames.sum() > 1000  # not a silent network
    d = soft.astype(np.int64) - frames
    assert np.corrcoef(frames.ravel(), soft.ravel())[0, 1] >= 0.99
    assert np.abs(d).sum() <= 0.08 * frames.sum()
    assert abs(int(d.sum())) <= 0.05 * frames.sum()
    assert np.abs(d).max() <= 0.15 * frames.max()


def test_softspeck_state_saturates_at_int16_max():
    # w 127, thr 1000: 7 events leave 889; then 300 events in one step add 38100. A 16-bit
    # state holds at most 32767 -> 32 spikes; without the clamp 889 + 32767 -> 33.
    ch = tiny([[127]], [[1]], [1000], [1])
    sp = SoftSpeck(ch, step_us=10_000)
    assert len(sp.feed(np.arange(7), np.zeros(7, int))) == 0
    assert len(sp.feed(10_000 + np.arange(300), np.zeros(300, int))) == 32


def test_softspeck_fresh_state_saturates_at_int16_max():
    ch = tiny([[127]], [[1]], [1000], [1])
    assert len(SoftSpeck(ch, step_us=10_000).feed(np.arange(300), np.zeros(300, int))) == 32


def test_softspeck_feeding_bin_by_bin_equals_one_call():
    ch, counts = _random_tiny(1)
    t, idx = _bin_events(counts, 1_000_000)
    whole = SoftSpeck(ch).feed(t, idx)
    sp = SoftSpeck(ch)
    cuts = np.searchsorted(t, np.arange(1, len(counts)) * 1_000_000)
    parts = [sp.feed(a, b) for a, b in zip(np.split(t, cuts), np.split(idx, cuts))]
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    assert len(whole) > 0


# ----- fits on the chip ------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(49, 63, 641), (100, 200, 256), (49, 64, 641), (100, 200, 100)])
def test_networks_that_fit(shape):
    rep = check_network_fit(*shape)
    assert rep.fits, rep.describe()
    assert rep.problems == []
    assert sorted(rep.cores) == ["feature", "output"]
    assert len(set(rep.cores.values())) == 2  # one core per layer
    for layer in rep.layers:
        km, nm = SPECK2F_CORES[rep.cores[layer.name]]
        assert layer.kernel_memory <= km and layer.neuron_memory <= nm
    assert "fits on Speck2f" in rep.describe()


def test_100_200_641_does_not_fit_and_names_the_output_kernel_memory():
    rep = check_network_fit(100, 200, 641)
    assert not rep.fits
    assert rep.cores == {}
    msg = " ".join(rep.problems)
    assert "'output'" in msg and "kernel memory" in msg
    assert "'feature'" not in msg  # the feature layer is fine
    assert str(200 * 2**10) in msg  # 204800 words
    assert "does NOT fit" in rep.describe()


def test_65_features_tip_the_output_layer_over_64ki():
    assert check_network_fit(49, 64, 641).fits  # 64 x 2^10 = 65536: exactly the largest core
    rep = check_network_fit(49, 65, 641)
    assert not rep.fits
    out = [l for l in rep.layers if l.name == "output"][0]
    assert out.kernel_memory == 65 * 2**10 > 64 * KI
    assert "'output'" in " ".join(rep.problems) and "kernel memory" in " ".join(rep.problems)


def test_memory_formulas_on_hand_examples():
    l = LayerSpec("x", c=2, kx=3, ky=3, f=5, fx=4, fy=3)
    assert l.kernel_memory == 2 * 2 ** (4 + 3)  # ceil(log2 9) = 4, ceil(log2 5) = 3
    assert l.neuron_memory == 5 * 2 ** (2 + 2)  # ceil(log2 3) = 2, ceil(log2 4) = 2
    one = LayerSpec("one", c=1, kx=1, ky=1, f=1)
    assert (one.kernel_memory, one.neuron_memory) == (1, 1)
    feat = LayerSpec("feature", c=1, kx=7, ky=7, f=63)
    assert feat.kernel_memory == 2 ** (6 + 6) and feat.neuron_memory == 63
    outp = LayerSpec("output", c=63, kx=1, ky=1, f=641)
    assert outp.kernel_memory == 63 * 1024 and outp.neuron_memory == 641
    assert LayerSpec("p", c=1, kx=1, ky=1, f=64).kernel_memory == 64
    assert LayerSpec("p", c=1, kx=1, ky=1, f=65).kernel_memory == 128


def test_too_many_layers_for_the_cores():
    layers = [LayerSpec(f"l{i}", 1, 1, 1, 1) for i in range(len(SPECK2F_CORES) + 1)]
    rep = check_fit(layers)
    assert not rep.fits
    assert any(f"{len(layers)} layers" in p and f"{len(SPECK2F_CORES)} cores" in p for p in rep.problems)
    assert check_fit(layers[:-1]).fits  # nine tiny layers: one per core


def test_layers_that_fit_alone_but_not_together():
    big = LayerSpec("big", c=64, kx=1, ky=1, f=1024)  # 64Ki kernel words: only cores 5 and 6
    assert big.kernel_memory == 64 * KI
    assert check_fit([big, LayerSpec("big2", 64, 1, 1, 1024)]).fits
    rep = check_fit([LayerSpec(f"big{i}", 64, 1, 1, 1024) for i in range(3)])
    assert not rep.fits
    assert any("not all at once" in p for p in rep.problems)


def test_neuron_memory_too_large():
    rep = check_fit([LayerSpec("wide", c=1, kx=1, ky=1, f=1, fx=512, fy=256)])
    assert not rep.fits
    assert "neuron memory" in rep.problems[0] and "'wide'" in rep.problems[0]


def test_the_default_preprocessing_adds_a_selection_layer():
    rep = check_network_fit(100, 200, 100, preprocessing=Preprocessing())
    assert [l.name for l in rep.layers] == ["selection", "feature", "output"]
    assert rep.fits
    sel = rep.layers[0]
    assert (sel.kx, sel.ky, sel.fx, sel.fy) == (8, 8, 10, 10)
