"""The float LENS network: training determinism, shapes, plasticity, localisation."""
from __future__ import annotations

import functools
import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lensd.core import metrics
from lensd.core.network import LensNetwork, TrainConfig, infer, train, train_feature_layer, train_output_layer
from lensd.maps import pipeline

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
ROOT = Path(__file__).resolve().parents[1]

ARRAYS = ("w_feat", "w_out", "thr_feat", "thr_out")
# Short schedules keep the unit tests fast; the toy map of conftest uses the full defaults.
FAST = TrainConfig(features=16, epochs_feat=8, epochs_out=16)


def _same(a: LensNetwork, b: LensNetwork) -> bool:
    return all(getattr(a, k).tobytes() == getattr(b, k).tobytes() for k in ARRAYS) and a.input_scale == b.input_scale


# ----- determinism and shapes ----------------------------------------------------------


def test_train_is_bit_identical_for_a_seed(toy_places):
    ref, _ = toy_places
    a = train(ref, replace(FAST, seed=7), input_scale=1 / 255)
    b = train(ref.copy(), replace(FAST, seed=7), input_scale=1 / 255)
    assert _same(a, b)


#: sha256 (first 16 hex digits) of the four arrays ``train`` makes of the toy places: FAST
#: with seed 7, and the full defaults with seed 0. The sums are in a fixed order
#: (:func:`lensd.core.network.ordered_dot`), so BLAS, SIMD width and thread count do not
#: enter: the same on x86-64 and aarch64 (``tools/aarch64_check.py --tests numerics``). A
#: numpy release that changed ``Generator``'s streams would change them too.
TRAINED_BITS = {7: "9e2d55acb0d2f8e4", 0: "fb02cdbb8e09396f"}


def _bits(net: LensNetwork) -> str:
    import hashlib

    return hashlib.sha256(b"".join(getattr(net, k).tobytes() for k in ARRAYS)).hexdigest()[:16]


def test_train_gives_the_same_bits_on_every_machine(toy_places):
    ref, _ = toy_places
    assert _bits(train(ref, replace(FAST, seed=7), input_scale=1 / 255)) == TRAINED_BITS[7]
    assert _bits(train(ref, TrainConfig(seed=0), input_scale=1 / 255)) == TRAINED_BITS[0]


def test_ordered_products_and_sums_add_in_index_order():
    from lensd.core.network import ordered_dot, ordered_sum

    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(7, 33)) * 10.0 ** rng.integers(-8, 8, (7, 33)), rng.normal(size=(33, 5))

    def in_order(i, j):  # Python floats: one rounding per multiply and per add, k = 0, 1, ...
        t = 0.0
        for k in range(a.shape[1]):
            t = t + float(a[i, k]) * float(b[k, j])
        return t

    got = ordered_dot(a, b)
    assert got.tobytes() == np.array([[in_order(i, j) for j in range(5)] for i in range(7)]).tobytes()
    assert np.allclose(got, a @ b, rtol=1e-9, atol=1e-9 * np.abs(a).max())
    x = rng.normal(size=(50, 4)) * 10.0 ** rng.integers(-8, 8, (50, 4))
    want = [0.0] * 4
    for row in x:
        want = [w + float(v) for w, v in zip(want, row)]
    assert ordered_sum(x).tobytes() == np.array(want).tobytes()
    assert ordered_dot(np.zeros((2, 0)), np.zeros((0, 3))).shape == (2, 3)
    with pytest.raises(ValueError, match="cannot multiply"):
        ordered_dot(a, a)


def test_train_differs_across_seeds(toy_places):
    ref, _ = toy_places
    a = train(ref, replace(FAST, seed=1), input_scale=1 / 255)
    b = train(ref, replace(FAST, seed=2), input_scale=1 / 255)
    assert not np.array_equal(a.w_feat, b.w_feat)
    assert not np.array_equal(a.w_out, b.w_out)


def test_train_shapes_and_dtypes(toy_places):
    ref, _ = toy_places
    net = train(ref, FAST, input_scale=1 / 255)
    assert net.shape == (49, 16, 40)
    assert net.w_feat.shape == (16, 49) and net.w_out.shape == (40, 16)
    assert net.thr_feat.shape == (16,) and net.thr_out.shape == (40,)
    for k in ARRAYS:
        assert getattr(net, k).dtype == np.float32
        assert np.isfinite(getattr(net, k)).all()
    assert (net.thr_feat >= 0).all() and (net.thr_out >= 0).all()
    assert net.input_scale == pytest.approx(1 / 255)
    out = infer(net, ref[:5])
    assert out.shape == (5, 40) and (out >= 0).all()


def test_default_input_scale_is_one_over_the_99_5th_percentile(toy_places):
    ref, _ = toy_places
    net = train(ref / 2, FAST)
    assert net.input_scale == pytest.approx(1 / np.percentile(ref / 2, 99.5))


@pytest.mark.parametrize(
    "bad",
    [np.zeros(49), np.zeros((0, 49)), np.full((3, 4), -1.0), np.full((3, 4), np.nan)],
    ids=["1-D", "empty", "negative", "nan"],
)
def test_train_rejects_bad_counts(bad):
    with pytest.raises(ValueError):
        train(bad, FAST)


def test_feature_layer_weights_keep_their_sign(toy_places):
    ref, _ = toy_places
    x = ref / 255
    w0 = train_feature_layer(x, replace(FAST, epochs_feat=0), np.random.default_rng(3))[0]
    w, _ = train_feature_layer(x, FAST, np.random.default_rng(3))
    # same seed, same initial connectivity: excitatory stay > 0, inhibitory < 0, absent 0
    assert ((w0 > 0) == (w > 0)).all() and ((w0 < 0) == (w < 0)).all() and ((w0 == 0) == (w == 0)).all()


def test_output_layer_reaches_its_target_on_its_own_sample(toy_places):
    """The forced-spike delta rule drives each place neuron to ~0.5 on its own place."""
    ref, _ = toy_places
    x = ref / 255
    rng = np.random.default_rng(0)
    cfg = TrainConfig()
    w1, _ = train_feature_layer(x, cfg, rng)
    f = np.maximum(x @ w1.T, 0)
    rate_prev = cfg.rate_feat[0] + (cfg.rate_feat[1] - cfg.rate_feat[0]) * np.arange(1, 64) / 63
    w2, thr2 = train_output_layer(f, cfg, rng, rate_prev)
    own = np.clip(np.einsum("ij,ij->i", w2, f) - thr2, 0, 1)
    assert own.mean() == pytest.approx(0.5, abs=0.1)


# ----- intrinsic threshold plasticity ---------------------------------------------------------


def _feature_activity(net: LensNetwork, counts: np.ndarray) -> np.ndarray:
    """The quantity ITP regulates: clip(W x - thr, 0, 1) per sample and feature."""
    x = counts * net.input_scale
    return np.clip(x @ net.w_feat.T.astype(np.float64) - net.thr_feat, 0.0, 1.0)


def test_itp_raises_thresholds_of_neurons_above_their_target(toy_places):
    # With targets well below the layer's activity, intrinsic plasticity must lift the
    # thresholds off their floor and bring activity down towards the targets.
    ref, _ = toy_places
    low = TrainConfig(rate_feat=(0.02, 0.05), seed=0)
    net_low = train(ref, low, input_scale=1 / 255)
    net_off = train(ref, TrainConfig(rate_feat=(0.02, 0.05), eta_itp=0.0, seed=0), input_scale=1 / 255)
    assert net_low.thr_feat.mean() > 0.05
    act_low = _feature_activity(net_low, ref).mean()
    act_off = _feature_activity(net_off, ref).mean()
    assert act_low < act_off
    assert act_low < 2 * 0.05  # at or below the top of the target range


def test_itp_floors_thresholds_at_zero(toy_map, toy_places):
    # The paper's rule keeps thresholds >= 0. With the balanced excitatory/inhibitory init
    # the mean drive of a feature is ~0, so at the default targets [0.4, 0.6] activity is
    # below target even at threshold 0: thresholds sit on the floor (documented, and the
    # trained thresholds are not used at inference). Never negative, never NaN.
    thr = toy_map.network.thr_feat
    assert np.isfinite(thr).all() and (thr >= 0).all()
    act = _feature_activity(toy_map.network, toy_places[0]).mean()
    assert act < TrainConfig().rate_feat[1]


# ----- localisation ---------------------------------------------------------------------------


@pytest.mark.parametrize("numerics", ["float", "chip"])
def test_trained_map_localises_the_toy_places(toy_map, toy_places, numerics):
    ref, qry = toy_places
    s = pipeline.scores(toy_map, pipeline.responses(toy_map, qry, numerics), numerics)
    assert s.shape == (40, 40)
    r1 = metrics.recall_at_n(s, np.eye(40), ns=(1,))[1]
    assert r1 >= 0.8, f"single-frame Recall@1 {r1:.3f} (chance 0.025)"


def test_an_untrained_network_does_not_localise(toy_places):
    """The localisation test can fail: random weights stay near chance."""
    ref, qry = toy_places
    m = pipeline.make_map(ref, replace(FAST, epochs_feat=0, epochs_out=0), input_scale=1 / 255)
    s = pipeline.scores(m, pipeline.responses(m, qry, "float"), "float")
    assert metrics.recall_at_n(s, np.eye(40), ns=(1,))[1] < 0.5


# ----- the original LENS model, run the original's way ----------------------------------------

RAW_OUT = DATA / "lens-reference-outputs" / "lens_sunset2_sunset1_raw_out.npy"
MODEL = DATA / "lens-models" / "sunset2_LENS_IN49_FN63_DB641.pth"
BRISBANE = DATA / "brisbane-event-vpr"


@functools.cache
def _bench():
    """tools/bench_brisbane.py as a module (tools/ is not a package)."""
    name = "_lensd_tools_bench_brisbane"
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / "bench_brisbane.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while the file executes
    spec.loader.exec_module(mod)
    return mod


def test_original_uniforms_shape_and_reuse():
    bench = _bench()
    u = bench.original_uniforms()
    assert u.shape == (250, 49) and u.dtype == np.float32
    assert ((u >= 0) & (u < 1)).all()
    assert abs(float(u.mean()) - 0.5) < 0.02
    np.testing.assert_array_equal(u, bench.original_uniforms())  # one U for every frame
    assert not np.array_equal(u, bench.original_uniforms(seed=51))


def test_original_inference_hand_example():
    """One input always on (p = 1), weights 0.75 and 1.5 (exact in float32), 10 steps."""
    frames = np.full((2, 1), 255.0)  # two frames: the state carries over
    out = _bench().original_inference(np.array([[0.75]]), np.array([[1.5]]), frames, steps=10)
    # frame 1, feature v: .75, 1.5|.5, 1.25|.25, 1.0|0, .75, 1.5|.5, 1.25|.25, 1.0|0, .75, 1.5|.5
    #   (x|y: spike, then y) -> spikes at steps 2 3 4 6 7 8 10; output += 1.5 at each:
    #   1.5|.5 -> 1, 2.0|0 -> 2, alternating -> 1+2+1+2+1+2+1 = 10, ending at v = .5
    # frame 2 from feature .5, output .5: feature spikes at 1 2 4 5 6 8 9 10, output
    #   2.0 -> 2, 1.5 -> 1, alternating -> 2+1+2+1+2+1+2+1 = 12 (reset per frame would give 10)
    np.testing.assert_array_equal(out, [[10.0], [12.0]])


def test_original_inference_clamps_the_membrane_at_minus_one():
    # frame 1: input 0 (w +0.75) and input 1 (w -3) always on: v = max(v + .75 - 3, -1) = -1
    # frame 2: input 1 off: from -1: -.25, .5, 1.25|.25, 1.0|0, .75, 1.5|.5, 1.25|.25,
    #   1.0|0, .75, 1.5|.5 -> 6 feature spikes, each one output spike (weight 1)
    frames = np.array([[255.0, 255.0], [255.0, 0.0]])
    out = _bench().original_inference(np.array([[0.75, -3.0]]), np.array([[1.0]]), frames, steps=10)
    np.testing.assert_array_equal(out, [[0.0], [6.0]])  # unclamped, frame 2 would be silent


@pytest.mark.skipif(not (RAW_OUT.is_file() and MODEL.is_file() and BRISBANE.is_dir()),
                    reason=f"shared LENS data not available ({DATA} absent)")
def test_imported_original_model_reproduces_the_shipped_raw_outputs():
    from lensd.io import dataset, pth

    m = pth.import_lens_pth(MODEL)
    q = dataset.load_frames(BRISBANE / "sunset1", BRISBANE / "sunset1.csv")
    out = _bench().original_inference(m.network.w_feat, m.network.w_out, q.reshape(len(q), -1))
    want = np.load(RAW_OUT)
    assert out.shape == want.shape == (724, 641)
    equal = (out == want).mean()
    assert equal >= 0.999, f"only {100 * equal:.4f} % of the spike counts equal the shipped ones"
