"""The Speck2f configuration of a map: hand-derived values, and the round trip.

Expected values are worked out here from the map's own arrays and the memory rules of
``../shared/docs/speck2f-samna-ros2.md`` 1b, not read off the builder.
"""
from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import sensor_events, synthetic_map

from lensd.core.chip import ChipNetwork, SoftSpeck
from lensd.core.frontend import FrontEnd
from lensd.devices.sim import SimDevice, source_from_events
from lensd.devices.speck_config import ChipConfigError, apply_to, build_config, read_back
from lensd.io.mapfile import Place, PlaceMap, Preprocessing

# ../shared/data beside the project (a worktree one level deeper also finds it)
SHARED = next((p / "shared" / "data" for p in Path(__file__).resolve().parents[1:4] if (p / "shared" / "data").is_dir()),
              Path(__file__).resolve().parents[2] / "shared" / "data")
MODELS = SHARED / "lens-models"
needs_models = pytest.mark.skipif(not MODELS.is_dir(), reason=f"LENS model files not available ({MODELS} absent)")


def test_synthetic_map_by_hand():
    m = synthetic_map()
    d = build_config(m)
    dvs = d["dvs_layer"]
    assert dvs["origin"] == {"x": 23, "y": 0} and dvs["cut"] == {"x": 102, "y": 79}  # inclusive: 23 + 80 - 1
    assert dvs["merge"] is True and dvs["pass_sensor_events"] is True
    assert d["dvs_filter"]["hot_pixel_filter_enable"] is False
    sel, feat, out = d["cnn_layers"]
    assert [c["name"] for c in d["cnn_layers"]] == ["selection", "feature", "output"]
    # memory by hand: selection kernel 1*2^(6+0) = 64, neurons 1*2^(4+4) = 256 -> any core;
    # feature kernel 1*2^(7+4) = 2048 -> any; output 12*2^(0+3) = 96 -> any. The fit check's
    # backtracking takes the first free core in order: 0, 1, 2.
    assert (sel["core"], feat["core"], out["core"]) == (0, 1, 2)
    assert dvs["destinations"][0] == {"layer": 0, "enable": True}
    assert sel["destinations"][0] == {"layer": 1, "enable": True, "pooling": 1}
    assert feat["destinations"][0] == {"layer": 2, "enable": True, "pooling": 1}
    assert not any(x["enable"] for x in out["destinations"])
    assert [c["monitor_enable"] for c in d["cnn_layers"]] == [False, False, True]
    # the selection core: 8x8 kernel, stride 8, one weight of 1 at pixel (3,3), threshold 1
    sd = sel["dimensions"]
    assert sd["kernel_size"] == 8 and sd["stride"] == {"x": 8, "y": 8}
    assert sd["input_shape"] == {"size": {"x": 80, "y": 80}, "feature_count": 1}
    assert sd["output_shape"] == {"size": {"x": 10, "y": 10}, "feature_count": 1}
    k = np.array(sel["weights"])
    assert k.shape == (1, 1, 8, 8) and k.sum() == 1 and k[0, 0, 3, 3] == 1
    assert sel["threshold_high"] == 1
    # the feature core: a 10x10 kernel on one channel; weights[f][0][x][y] = w[f, 10y + x]
    fd = feat["dimensions"]
    assert fd["kernel_size"] == 10 and fd["output_shape"] == {"size": {"x": 1, "y": 1}, "feature_count": 12}
    w = feat["weights"]
    for f, x, y in ((0, 0, 0), (3, 7, 2), (11, 2, 9), (5, 9, 0)):
        assert w[f][0][x][y] == (7 * f + 3 * (10 * y + x)) % 11 - 5
    # x and y are not interchangeable here: (3, 7, 2) and (3, 2, 7) differ
    assert w[3][0][7][2] != w[3][0][2][7]
    # the output core: a 1x1 kernel on 12 channels; weights[p][f][0][0] = w_out[p, f]
    od = out["dimensions"]
    assert od["kernel_size"] == 1 and od["input_shape"] == {"size": {"x": 1, "y": 1}, "feature_count": 12}
    for p, f in ((0, 0), (4, 11), (2, 5)):
        assert out["weights"][p][f][0][0] == 9 * ((5 * p + 2 * f) % 13 - 6)
    assert (feat["threshold_high"], feat["threshold_low"]) == (40, -40)
    assert (out["threshold_high"], out["threshold_low"]) == (30, -30)
    assert all(c["return_to_zero"] is False for c in d["cnn_layers"])
    assert np.array(out["neurons_initial_value"]).shape == (5, 1, 1) and not np.any(out["neurons_initial_value"])
    assert feat["biases"] == [0] * 12 and feat["leak_enable"] is False
    assert d["lensd"]["output_core"] == 2 and d["lensd"]["slow_clock_hz"] is None
    json.loads(json.dumps(d))  # plain data


def test_leak_and_hot_pixels_set_biases_filter_and_slow_clock():
    m = synthetic_map(leak=2)
    m.preprocessing = Preprocessing(hot_pixel_hz=200.0)
    d = build_config(m)
    feat = d["cnn_layers"][1]
    assert feat["biases"] == [-2] * 12 and feat["leak_enable"] is True
    assert d["lensd"]["slow_clock_hz"] == 1000.0  # the software Speck's 1 ms leak tick
    assert d["dvs_filter"]["enable"] and d["dvs_filter"]["hot_pixel_filter_enable"]
    assert d["dvs_filter"]["threshold"] == 1  # 200 Hz / 1000 Hz ticks, at least 1


def test_maps_the_chip_cannot_take_are_refused_with_the_reason():
    m = synthetic_map()
    m.chip.thr_feat[3] = 41
    with pytest.raises(ChipConfigError, match="per-neuron thresholds 40..41"):
        build_config(m)
    big = synthetic_map(features=200, places=641)
    with pytest.raises(ChipConfigError, match="does not fit"):
        build_config(big)


def test_stride_one_map_has_no_selection_core():
    m = synthetic_map()
    pre = Preprocessing(sensor_size=(128, 128), roi_origin=(10, 20), roi_cut=(19, 29), stride=1, pixel=(0, 0))
    m.preprocessing = pre
    d = build_config(m)
    assert [c["name"] for c in d["cnn_layers"]] == ["feature", "output"]
    assert d["dvs_layer"]["cut"] == {"x": 19, "y": 29}
    assert d["cnn_layers"][0]["dimensions"]["input_shape"]["size"] == {"x": 10, "y": 10}


def _run_both(m, ev):
    """Output spikes of the software Speck from the map, and from the configuration read back."""
    src = source_from_events(ev, loop=False)
    ticks = itertools.count(0.0, src.duration_us / 1e6)  # each look at the clock: the whole recording later
    sim = SimDevice(src, clock=lambda: next(ticks), max_read_us=src.duration_us)  # all of it in one read
    sim.load_map(m)
    a, _ = sim.read(0.0)
    lut, layers = read_back(build_config(m))
    assert [l.name for l in layers] == [l.name for l in m.chip.layers]
    soft = SoftSpeck(ChipNetwork.from_layers(layers))
    idx = lut.ravel()[ev["y"].astype(np.int64) * lut.shape[1] + ev["x"]]
    keep = idx >= 0
    t0 = (int(ev["t"][0]) // 1_000_000) * 1_000_000
    b = soft.feed(ev["t"][keep] - t0, idx[keep])
    return a, b, lut


def test_round_trip_synthetic_map_same_spikes():
    m = synthetic_map()
    ev = sensor_events()
    a, b, lut = _run_both(m, ev)
    assert (lut == FrontEnd.from_preprocessing(m.preprocessing).lookup_table()).all()
    assert len(a) > 50  # the test means something: the network spikes
    assert np.array_equal(a, b)


@pytest.mark.parametrize("sizes", [(5,), (12, 9, 5)])
def test_round_trip_chains_of_one_and_three_layers(sizes):
    """Maps of other kinds than the paper's two layers: the first layer a kernel on the grid,
    every later one a 1x1 convolution on the previous layer's channels."""
    from lensd.core.chip import ChipLayer

    base = synthetic_map()
    layers, n_in = [], 100
    for j, n in enumerate(sizes):
        w = ((np.add.outer(np.arange(n) * 7, np.arange(n_in) * 3) + j) % 11 - 4).astype(np.int8)
        thr = 30 if j == 0 else 20
        layers.append(ChipLayer(f"layer{j}", w, np.full(n, thr, np.int16), -thr, 0, 1.0))
        n_in = n
    m = PlaceMap(network=base.network, chip=ChipNetwork.from_layers(layers), preprocessing=base.preprocessing,
                 places=[Place(i) for i in range(sizes[-1])])
    d = build_config(m)
    assert [c["name"] for c in d["cnn_layers"]] == ["selection"] + [f"layer{j}" for j in range(len(sizes))]
    assert d["lensd"]["places"] == sizes[-1] and sum(c["monitor_enable"] for c in d["cnn_layers"]) == 1
    if len(sizes) == 3:  # the middle layer: 12 channels in, 9 out, a 1x1 kernel
        mid = d["cnn_layers"][2]
        assert np.array(mid["weights"]).shape == (9, 12, 1, 1)
        assert mid["weights"][4][7][0][0] == (4 * 7 + 7 * 3 + 1) % 11 - 4
    a, b, _ = _run_both(m, sensor_events())
    assert len(a) > 20 and np.array_equal(a, b)


def test_apply_to_sets_samna_fields_and_refuses_unknown_ones():
    from samna_standin import speck_configuration

    d = build_config(synthetic_map())
    cfg = apply_to(speck_configuration(), d)
    assert cfg.dvs_layer.cut.x == 102 and cfg.dvs_layer.destinations[0].layer == 0
    assert cfg.cnn_layers[1].dimensions.kernel_size == 10
    assert cfg.cnn_layers[2].monitor_enable is True and cfg.cnn_layers[5].weights == []
    d["dvs_layer"]["no_such_field"] = 1
    with pytest.raises(AttributeError):
        apply_to(speck_configuration(), d)


@needs_models
@pytest.mark.parametrize("name", ["sunset2_LENS_IN49_FN63_DB641.pth", "example-reference_LENS_IN100_FN200_DB100.pth"])
def test_original_lens_models_by_hand(name):
    from lensd.io.pth import import_lens_pth, read_state_dict

    m = import_lens_pth(MODELS / name)
    sd = read_state_dict(MODELS / name)
    wf, wo = sd["feature_layer.w.weight"].astype(np.float64), sd["output_layer.w.weight"].astype(np.float64)
    d = build_config(m)
    layers = {c["name"]: c for c in d["cnn_layers"]}
    feat, out = layers["feature"], layers["output"]
    # one scale per layer maps the largest |w| to 127 (chip.quantize)
    q = lambda w, v: int(np.rint(v / (np.abs(w).max() / 127)))  # noqa: E731
    if "IN49" in name:
        # 7x7 Brisbane frames: no selection; feature 1*2^(6+6) = 4096 words fits any core,
        # output 63*2^(0+10) = 64512 only cores 5-6 (64Ki): output -> 5, feature -> 0
        assert list(layers) == ["feature", "output"]
        assert (feat["core"], out["core"]) == (0, 5)
        assert d["dvs_layer"]["origin"] == {"x": 0, "y": 0} and d["dvs_layer"]["cut"] == {"x": 6, "y": 6}
        assert d["dvs_layer"]["destinations"][0]["layer"] == 0
        side, nf, npl = 7, 63, 641
        assert d["lensd"]["notes"]  # a 7x7 sensor is not the Speck's: said so
    else:
        # DAVIS128 80x80 ROI, stride 8: selection 64/256 words (any core); feature
        # 1*2^(7+8) = 32768 and output 200*2^(0+7) = 25600 both need cores 3-6:
        # feature -> 3, output -> 4, selection -> 0
        assert list(layers) == ["selection", "feature", "output"]
        assert (layers["selection"]["core"], feat["core"], out["core"]) == (0, 3, 4)
        assert d["dvs_layer"]["origin"] == {"x": 23, "y": 0} and d["dvs_layer"]["cut"] == {"x": 102, "y": 79}
        assert np.array(layers["selection"]["weights"])[0, 0, 3, 3] == 1
        assert layers["selection"]["destinations"][0]["layer"] == 3
        side, nf, npl = 10, 200, 100
    assert feat["dimensions"]["kernel_size"] == side
    assert np.array(feat["weights"]).shape == (nf, 1, side, side)
    assert np.array(out["weights"]).shape == (npl, nf, 1, 1)
    assert feat["destinations"][0] == {"layer": out["core"], "enable": True, "pooling": 1}
    assert out["monitor_enable"] and not feat["monitor_enable"]
    rng = np.random.default_rng(1)
    for _ in range(6):
        f, x, y = int(rng.integers(nf)), int(rng.integers(side)), int(rng.integers(side))
        assert feat["weights"][f][0][x][y] == q(wf, wf[f, y * side + x])
        p, c = int(rng.integers(npl)), int(rng.integers(nf))
        assert out["weights"][p][c][0][0] == q(wo, wo[p, c])
    # thresholds: the map's one per layer; the floor minus one threshold
    for c, layer in ((feat, m.chip.layers[0]), (out, m.chip.layers[1])):
        assert c["threshold_high"] == int(layer.thr[0]) and c["threshold_low"] == -int(layer.thr[0])
    # the round trip on this model, where its sensor allows it
    if "IN100" in name:
        a, b, _ = _run_both(m, sensor_events(seconds=2, rate=20000))
        assert np.array_equal(a, b)


def test_cli_chip_config_json_and_text(tmp_path):
    from lensd.io import mapfile

    p = tmp_path / "s.lensmap"
    mapfile.save(synthetic_map(), p)
    env_py = [sys.executable, "-m", "lensd", "map", "chip-config", str(p)]
    r = subprocess.run(env_py + ["--json"], capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert [c["core"] for c in obj["cnn_layers"]] == [0, 1, 2] and "dvs_filter" in obj
    r = subprocess.run(env_py, capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert r.returncode == 0 and "core 1 (feature)" in r.stdout
