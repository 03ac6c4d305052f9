"""A place layer split over several cores: the fit check, the software Speck on the split
graph (spike for spike the unsplit layer), the configuration and its read-back."""
import numpy as np
import pytest

from lensd.core.chip import (
    ChipLayer,
    ChipNetwork,
    LayerSpec,
    SoftSpeck,
    check_fit,
    check_network_fit,
    most_places,
    split_graph,
)


def test_a_place_layer_too_big_for_one_core_is_split_over_two():
    rep = check_network_fit(49, 63, 2048)
    assert rep.fits and rep.split and not rep.relays
    assert [(p.start, p.stop) for p in rep.parts] == [(0, 1024), (1024, 2048)]
    assert rep.routes == {rep.cores["feature"]: [p.core for p in rep.parts]}
    assert not check_network_fit(49, 63, 641).split  # what fits one core stays on one


def test_more_parts_take_relays_and_the_limit_is_named():
    rep = check_network_fit(49, 63, 3000)
    assert rep.fits and len(rep.parts) == 4 and len(rep.relays) == 2
    used = [rep.cores["feature"], *(p.core for p in rep.parts), *rep.relays]
    assert len(set(used)) == len(used)
    bad = check_network_fit(49, 63, 4000)
    assert not bad.fits and "at most 3328 places" in bad.problems[-1]


def test_most_places_per_kind_for_49_inputs():
    stdp = most_places([LayerSpec("feature", 1, 7, 7, 63)], 63)
    template = most_places([LayerSpec("knee", 1, 7, 7, 196), LayerSpec("compress", 196, 1, 1, 49)], 49)
    assert stdp[0] >= 2048 and template[0] >= 2048


def _random_chain(rng, places, inputs=16, hidden=12):
    w1 = rng.integers(-20, 60, (hidden, inputs)).astype(np.int8)
    w2 = rng.integers(-30, 90, (places, hidden)).astype(np.int8)
    return ChipNetwork.from_layers([
        ChipLayer("feature", w1, np.full(hidden, 40, np.int16), -40, 0, 1.0),
        ChipLayer("place", w2, np.full(places, 200, np.int16), -200, 0, 1.0)])


@pytest.mark.parametrize("parts", [2, 3, 5])
def test_software_speck_on_the_split_graph_equals_the_unsplit_layer(parts):
    rng = np.random.default_rng(parts)
    places = 90
    chip = _random_chain(rng, places)
    # a small chip where the place layer needs `parts` cores (core 0 holds the feature layer)
    specs = [LayerSpec("feature", 1, 4, 4, 12), LayerSpec("place", 12, 1, 1, places)]
    cores = [(300, 16), (12 * 64, 1024), (12 * 64, 1024)] if parts == 2 else [(300, 16)] + [(12 * 32, 1024)] * 8
    if parts == 5:
        specs[-1] = LayerSpec("place", 12, 1, 1, 150)
        chip = _random_chain(rng, 150)
    rep = check_fit(specs, cores)
    assert rep.fits and len(rep.parts) == parts and len(rep.relays) == parts - 2
    graph = split_graph(chip, rep)
    t = np.sort(rng.integers(0, 3_000_000, 20_000))
    idx = rng.integers(0, 16, len(t))
    a = SoftSpeck(chip, step_us=10_000).feed(t, idx)
    b = SoftSpeck(graph, step_us=10_000).feed(t, idx)
    assert len(a) > 100
    np.testing.assert_array_equal(a, b)


def test_split_configuration_read_back_runs_spike_for_spike_the_unsplit_map():
    import itertools

    from helpers import sensor_events, synthetic_map

    from lensd.devices.sim import SimDevice, source_from_events
    from lensd.devices.speck import spikes_from_samna
    from lensd.devices.speck_config import build_config, read_graph, summary

    m = synthetic_map(places=2500)  # 12 features: 1024 places per core at most, so 3 parts and a relay
    d = build_config(m)
    parts = d["lensd"]["output_parts"]
    assert [(p["start"], p["stop"]) for p in parts][-1][1] == 2500 and len(parts) == 3
    names = [c["name"] for c in d["cnn_layers"]]
    assert names == ["selection", "feature", "output", "output#1", "output#2", "relay#0"]
    fan = {c["core"]: [x["layer"] for x in c["destinations"] if x["enable"]] for c in d["cnn_layers"]}
    assert all(len(v) <= 2 for v in fan.values())
    assert len(fan[d["lensd"]["layers"]["feature"]]) == 2  # the layer before the places sends to two
    assert sum(c["monitor_enable"] for c in d["cnn_layers"]) == 3
    assert "relay#0" in summary(d)

    ev = sensor_events()
    src = source_from_events(ev, loop=False)
    ticks = itertools.count(0.0, src.duration_us / 1e6)
    sim = SimDevice(src, clock=lambda: next(ticks), max_read_us=src.duration_us)
    sim.load_map(m)
    a, _ = sim.read(0.0)
    lut, graph = read_graph(d)
    assert graph.places == 2500 and len(graph.nodes) == 5
    idx = lut.ravel()[ev["y"].astype(np.int64) * lut.shape[1] + ev["x"]]
    keep = idx >= 0
    t0 = (int(ev["t"][0]) // 1_000_000) * 1_000_000
    b = SoftSpeck(graph).feed(ev["t"][keep] - t0, idx[keep])
    assert len(a) > 50 and (b["place"] >= 1024).any()
    np.testing.assert_array_equal(a, b)

    class Spike:  # what the chip's monitor gives: the core and the feature within it
        def __init__(self, t, layer, feature):
            self.timestamp, self.layer, self.feature = t, layer, feature

    core_of = [next(p for p in parts if p["start"] <= x < p["stop"]) for x in b["place"]]
    evs = [Spike(int(t), p["core"], int(x) - p["start"]) for t, x, p in zip(b["t"], b["place"], core_of)]
    np.testing.assert_array_equal(spikes_from_samna(evs, parts)["place"], b["place"])
