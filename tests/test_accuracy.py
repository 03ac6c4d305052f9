"""The template map kind, the N-layer chip chain and the flexible sequence matcher."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import live, places

from lensd.config import MatcherConfig
from lensd.core import chip, matching, metrics, models
from lensd.errors import DataError
from lensd.io import mapfile
from lensd.maps import pipeline


def _route(n=120, d=40, seed=0):
    """A map traverse of n places with smooth, place-specific features (n, d)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n + 8, d))
    k = np.exp(-0.5 * (np.arange(-4, 5) / 1.5) ** 2)
    smooth = np.stack([np.convolve(base[:, j], k, mode="valid") for j in range(d)], axis=1)[:n]
    return smooth


def _scores(feats_q, feats_r):
    zq = matching.standardise_rows(feats_q)
    zr = matching.standardise_rows(feats_r)
    return matching.standardise_rows(zq @ zr.T)


def _query(ref, positions, rng, noise=0.8, still=()):
    q = ref[np.clip(np.rint(positions).astype(int), 0, len(ref) - 1)] + noise * rng.normal(size=(len(positions), ref.shape[1]))
    for i in still:  # standing still: a bin of sensor noise only
        q[i] = noise * rng.normal(size=ref.shape[1])
    return q


def _recall(seq, truth, L):
    return metrics.recall_at_n(seq[L - 1:], truth[L - 1:], ns=(1,))[1]


def _truth(positions, n, tol=1):
    gt = np.zeros((len(positions), n))
    gt[np.arange(len(positions)), np.clip(np.rint(positions).astype(int), 0, n - 1)] = 1
    return metrics.tolerance_truth(gt, tol)


@pytest.mark.parametrize("profile", ["half", "double", "stops"])
def test_flexible_follows_speed_changes_and_stops_where_the_diagonal_fails(profile):
    rng = np.random.default_rng(1)
    ref = _route()
    still: list[int] = []
    if profile == "half":
        pos = np.arange(0, 110, 0.5)
    elif profile == "double":
        pos = np.arange(0, 118, 2.0)
    else:  # stops: drive at map pace, stand still 6 bins three times
        pos = []
        for k in range(115):
            pos.append(k)
            if k in (20, 45, 70, 95):
                for _ in range(8):
                    pos.append(k)
                    still.append(len(pos) - 1)
        pos = np.array(pos, float)
    q = _query(ref, pos, rng, still=still)
    single = _scores(q, ref)
    activity = np.where(np.isin(np.arange(len(q)), still), 1.0, 10.0)
    truth = _truth(pos, len(ref))
    L = 10
    diag = matching.OnlineMatcher(len(ref), L).score_matrix(single)
    flex = matching.FlexibleMatcher(len(ref), L, gate=2.0).score_matrix(single, activity)
    r_diag, r_flex = _recall(diag, truth, L), _recall(flex, truth, L)
    assert r_flex >= 0.75, (r_flex, r_diag)
    assert r_flex >= r_diag + (0.1 if profile == "stops" else 0.3), (r_flex, r_diag)


def test_flexible_loses_nothing_on_a_steady_traverse():
    rng = np.random.default_rng(2)
    ref = _route(seed=3)
    pos = np.arange(0, 120, 1.0)
    single = _scores(_query(ref, pos, rng, noise=1.5), ref)
    truth = _truth(pos, len(ref))
    for L in (4, 10):
        diag = _recall(matching.OnlineMatcher(len(ref), L).score_matrix(single), truth, L)
        flex = _recall(matching.FlexibleMatcher(len(ref), L).score_matrix(single), truth, L)
        assert flex >= diag - 1e-9, (L, flex, diag)


def test_flexible_equals_diagonal_at_length_one_and_skips_unusable_map_bins():
    rng = np.random.default_rng(4)
    s = rng.normal(size=(20, 30))
    np.testing.assert_allclose(matching.FlexibleMatcher(30, 1).score_matrix(s), s)
    usable = np.ones(30, bool)
    usable[10:15] = False
    mt = matching.FlexibleMatcher(30, 5, usable=usable)
    for row in s:
        m = mt.push(row)
        assert not 10 <= m.place < 15


def test_activity_gate_from_the_map_traverse():
    act = np.array([50.0, 48, 3, 2.5, 52, 47, 60])
    gate, usable = matching.activity_gate(act)
    assert gate == pytest.approx(np.quantile(act, matching.GATE_QUANTILE))
    assert 2.5 < gate < 3  # the quiet tail of the traverse, not its one quietest bin
    np.testing.assert_array_equal(usable, act > gate)
    assert matching.activity_gate(None) == (0.0, None)
    mt = matching.FlexibleMatcher(7, 3, gate=gate, usable=usable)
    first = mt.push(np.eye(7)[4] * 3, activity=40.0)
    held = mt.push(np.eye(7)[0] * 3, activity=1.0)  # standing still: the answer stands
    assert held.place == first.place == 4 and mt.held == 1 and mt.bins_seen == 1


def test_one_dull_second_in_the_map_does_not_set_the_gate():
    """Round 1 gated at 1.1 x the map traverse's quietest bin: one outlier second (here at
    1, the rest near 50) put the gate far below a query's stop (at 4), which then was
    matched as driving. The gate is the traverse's low tail, so the stop is held."""
    rng = np.random.default_rng(0)
    act = np.clip(rng.normal(50.0, 8.0, 300), 20, None)
    act[[40, 41, 42]] = (1.0, 6.0, 7.0)
    gate, usable = matching.activity_gate(act)
    assert 1.1 * act.min() < 4.0 < gate < np.quantile(act, 0.05)
    assert usable.sum() >= 290 and not usable[40]
    mt = matching.FlexibleMatcher(len(act), 4, gate=gate, usable=usable)
    moving = mt.push(np.eye(len(act))[100] * 3, activity=45.0)
    stop = [mt.push(np.eye(len(act))[200] * 3, activity=4.0) for _ in range(5)]
    assert mt.held == 5 and all(s.place == moving.place == 100 for s in stop)


def test_speed_prior_learns_the_querys_pace_from_its_steps():
    sp = matching.SpeedPrior(4)
    start = sp.costs()
    np.testing.assert_allclose(start, matching.STEP_COST * np.abs(np.arange(5) - 1.0), atol=1e-9)
    for _ in range(40):
        sp.observe(2, 2.0)  # a query at twice the map's pace, match scores ~2
    c = sp.costs()
    assert int(np.argmin(c)) == 2 and c[2] == 0.0 and c[1] > 0
    assert sp.mu == pytest.approx(2.0)
    steady = matching.SpeedPrior(4)
    for _ in range(40):
        steady.observe(1, 1.75)
    c = steady.costs()
    assert int(np.argmin(c)) == 1 and np.all(np.delete(c, 1) > np.delete(start, 1))  # towards the diagonal
    steady.observe(None, 1.75)  # no previous confident answer: mu sample only, no step
    np.testing.assert_allclose(steady.costs(), c)


def _drive(ref, pos, rng, noise=0.8):
    q = _query(ref, pos, rng, noise=noise)
    return _scores(q, ref), _truth(pos, len(ref))


def test_the_flexible_matcher_adapts_its_step_costs_to_the_query():
    rng = np.random.default_rng(7)
    ref = rng.normal(size=(200, 40))  # distinct places: confident answers (a smooth route gives
    # few, and then the prior just keeps its starting belief)
    single, truth = _drive(ref, np.arange(0, 190, 2.0), rng)
    mt = matching.FlexibleMatcher(len(ref), 10)
    seq = mt.score_matrix(single)
    assert int(np.argmin(mt.costs())) == 2  # it learnt the double pace
    fixed = matching.FlexibleMatcher(len(ref), 10, step_cost=1.0)
    assert _recall(seq, truth, 10) >= _recall(fixed.score_matrix(single), truth, 10)
    np.testing.assert_allclose(fixed.costs(), np.abs(np.arange(5) - 1.0))
    single, truth = _drive(ref, np.arange(0, 190, 1.0), rng, noise=1.5)
    seq = mt.score_matrix(single)  # score_matrix resets: a new query, a new prior
    c = mt.costs()
    assert int(np.argmin(c)) == 1 and c[0] > matching.STEP_COST and c[2] > matching.STEP_COST
    diag = matching.OnlineMatcher(len(ref), 10).score_matrix(single)
    assert _recall(seq, truth, 10) >= _recall(diag, truth, 10) - 1e-9


def test_held_bins_teach_the_speed_prior_nothing():
    rng = np.random.default_rng(9)
    ref = rng.normal(size=(100, 40))
    single, _ = _drive(ref, np.arange(0, 95, 1.0), rng)
    mt = matching.FlexibleMatcher(len(ref), 5, gate=1.0)
    for row in single[:40]:
        mt.push(row, activity=5.0)
    before = (mt.speed.counts.copy(), len(mt.speed._mus))
    assert before[0].sum() > 0  # it was learning
    for row in single[40:60]:
        mt.push(row, activity=0.5)  # standing still: held
    assert mt.held == 20
    np.testing.assert_array_equal(mt.speed.counts, before[0])
    assert len(mt.speed._mus) == before[1]


def _template_map(n=40, inputs=49, seed=0, peaky=True):
    rng = np.random.default_rng(seed)
    base = rng.gamma(0.4 if peaky else 8.0, 20.0, size=(n, inputs))
    return np.rint(np.clip(base, 0, 255)), pipeline.make_map(np.rint(np.clip(base, 0, 255)), model="template")


def test_compression_strength_follows_the_frames():
    peaky, _ = _template_map(peaky=True)
    flat, _ = _template_map(peaky=False)
    assert models.compression_strength(peaky) > 0.8
    assert models.compression_strength(flat) == 0.0


def test_integer_outputs_equal_the_float_model_within_the_quantisation_bound():
    counts, m = _template_map()
    rng = np.random.default_rng(5)
    q = np.rint(counts * rng.uniform(0.6, 1.4, size=counts.shape))
    # one time step per bin, no carry: each layer's count is floor(max(Q x, 0) / t) exactly
    ints = chip.run_frames(m.chip, q.astype(np.int64), steps=1, carry=False).astype(np.float64)
    fl = models.infer_chain(m.network, q)
    # the bound, layer by layer: weight rounding (half a step per input) and the inputs'
    # error through |Q|, over the threshold, plus one for the floor
    f, e = q.astype(np.float64), np.zeros_like(q, dtype=np.float64)
    for cl, fl_layer in zip(m.chip.layers, m.network.layers):
        qa = np.abs(cl.w.astype(np.float64))
        t = float(cl.thr[0])
        e = (0.5 * np.abs(f).sum(axis=1, keepdims=True) + e @ qa.T) / t + 1.0
        f = np.maximum(f @ fl_layer.w.astype(np.float64).T, 0) / fl_layer.thr.astype(np.float64)
    assert np.all(np.abs(ints - fl) <= e + 1e-6)
    assert ints.sum() > 0


def test_template_map_round_trips_and_the_fit_check_names_each_layer_core():
    counts, m = _template_map()
    data = mapfile.dumps(m)
    assert data[8:10] == (2).to_bytes(2, "little")  # chain maps: format version 2
    back = mapfile.loads(data)
    assert back.kind == "template" and back.map_id == m.map_id
    for a, b in zip(m.chip.layers, back.chip.layers):
        assert a.name == b.name and a.vmin == b.vmin and a.scale == b.scale
        np.testing.assert_array_equal(a.w, b.w)
        np.testing.assert_array_equal(a.thr, b.thr)
    np.testing.assert_array_equal(chip.run_frames(m.chip, counts[:5].astype(int)), chip.run_frames(back.chip, counts[:5].astype(int)))
    fit = chip.check_chip_fit(back.chip, back.preprocessing)
    assert fit.fits
    assert set(fit.cores) == {"knee", "compress", "place"} and len(set(fit.cores.values())) == 3
    assert mapfile.summary(back)["kind"] == "template"
    text = fit.describe()
    for name, core in fit.cores.items():
        assert f"-> core {core}" in [ln for ln in text.splitlines() if ln.startswith(name)][0][-12:] or f"core {core}" in text


def test_old_stdp_maps_still_load_as_version_one():
    rng = np.random.default_rng(6)
    m = pipeline.make_map(rng.poisson(20, (12, 49)).astype(float), pipeline.TrainConfig(features=8, epochs_feat=2, epochs_out=2))
    data = mapfile.dumps(m)
    assert data[8:10] == (1).to_bytes(2, "little")
    back = mapfile.loads(data)
    assert back.kind == "stdp" and [l.name for l in back.chip.layers] == ["feature", "output"]


def test_a_corrupted_core_layout_is_refused():
    import json

    _, m = _template_map()
    data = mapfile.dumps(m)
    hl = int.from_bytes(data[12:16], "little")
    header = json.loads(data[16:16 + hl])
    header["cores"] = {"knee": 8, "compress": 8, "place": 8}
    hb = json.dumps(header, sort_keys=True).encode()
    hb += b" " * (-(16 + len(hb)) % 8)
    import hashlib
    body = data[:12] + len(hb).to_bytes(4, "little") + hb + data[16 + hl:-32]
    with pytest.raises(mapfile.MapError, match="cores"):
        mapfile.loads(body + hashlib.sha256(body).digest())


def test_extend_places_adds_templates_and_leaves_old_places_alone():
    counts, m = _template_map(n=40)
    old, new = counts[:30], counts[30:]
    m30 = pipeline.make_map(old, model="template")
    net, ch = models.extend_places(m30.network, m30.chip, new)
    assert ch.shape[2] == 40
    np.testing.assert_array_equal(ch.layers[-1].w[:30], m30.chip.layers[-1].w)
    out = chip.run_frames(ch, new.astype(int), carry=False)
    assert (out.argmax(axis=1) == np.arange(30, 40)).mean() >= 0.8


def test_the_daemon_builds_the_maps_matcher_from_map_and_config():
    from lensd.daemon import localiser

    _, m = _template_map()
    assert isinstance(localiser.new_matcher(m, MatcherConfig()), matching.PacedMatcher)
    assert isinstance(localiser.new_matcher(m, MatcherConfig(kind="flexible")), matching.FlexibleMatcher)
    assert isinstance(localiser.new_matcher(m, MatcherConfig(kind="diagonal")), matching.OnlineMatcher)
    mt = localiser.new_matcher(m, MatcherConfig())
    gate, _ = matching.activity_gate(m.calibration["place_activity"])
    assert mt.gate == gate > 0
    m.matching["kind"] = "zigzag"
    with pytest.raises(DataError, match="matcher"):
        localiser.new_matcher(m, MatcherConfig())


# ----- the default map kind end to end: software Speck events through the in-process daemon -----


@pytest.fixture(scope="module")
def template_route(tmp_path_factory):
    from lensd.io import synth
    from lensd.io.eventfiles import write_events_npz
    from lensd.maps.demo import train_route_map

    d = tmp_path_factory.mktemp("troute")
    pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=40.0))
    m = train_route_map(pair, sequence_length=4)  # the default kind
    mapfile.save(m, d / "a.lensmap")
    write_events_npz(d / "query.npz", pair.query.events)
    return d, m, pair


def test_the_daemon_localises_with_a_template_map_on_the_software_speck(template_route, tmp_path):
    from lensd.devices.sim import SimDevice, source_from_events
    from lensd.io.eventfiles import read_events

    d, m, pair = template_route
    assert m.kind == models.DEFAULT_KIND == "template" and m.matching["kind"] == "paced"
    n_q, n_r = pair.ground_truth.shape
    ev = read_events(d / "query.npz")
    factory = lambda cfg: SimDevice(source_from_events(ev, loop=False, description="template"), speed=20.0)  # noqa: E731
    with live((d, m), tmp_path, robot="t1", factory=factory) as (dmn, bus, c, maps):
        assert c.wait(lambda g: len(places(g)) >= n_q - 2, timeout=60)
        assert isinstance(dmn.localiser.loaded.matcher, matching.PacedMatcher)
    got = [p for p in places(c.got) if p["bin"] < n_q]
    assert {p["map_id"] for p in got} == {m.map_id}
    truth = metrics.tolerance_truth(pair.ground_truth, 2)
    ok = [p for p in got if p["status"] == "ok" and not p["warmup"]]
    assert len(ok) >= n_q // 2
    recall = float(np.mean([truth[p["bin"], p["place"]] > 0 for p in ok]))
    print(f"daemon, template map, software Speck: Recall@1 {recall:.3f} over {len(ok)} bins (chance {5 / n_r:.3f})")
    assert recall > max(0.5, 3 * 5 / n_r), recall


def test_a_template_map_extends_through_the_map_kind_extenders():
    counts, m = _template_map(n=40)
    old, new = counts[:30], counts[30:]
    m30 = pipeline.make_map(old, model="template")
    seen = []
    ext = pipeline.extend_map(m30, new, progress=lambda d, t, w="": seen.append((d, t, w)))
    assert ext.kind == "template" and ext.shape[2] == 40 and seen
    np.testing.assert_array_equal(ext.chip.layers[-1].w[:30], m30.chip.layers[-1].w)
    for a, b in zip(ext.chip.layers[:-1], m30.chip.layers[:-1]):
        np.testing.assert_array_equal(a.w, b.w)
    act = ext.calibration["place_activity"]
    assert act.shape == (40,) and np.all(act > 0)
    # the new places are found: their own frames pick them
    resp = pipeline.responses(ext, new, "chip")
    assert np.mean(pipeline.scores(ext, resp, "chip").argmax(axis=1) == np.arange(30, 40)) >= 0.9
    back = mapfile.loads(mapfile.dumps(ext))
    assert back.map_id == ext.map_id and len(back.training["extended"]) == 1


def _level_route(n=40, inputs=49, seed=0):
    """Dense, flat frames (a Poisson count per pixel) whose places share a few shapes and
    differ in their level: what the z-scored templates alone cannot tell apart."""
    rng = np.random.default_rng(seed)
    shapes = rng.gamma(8.0, 1.0, size=(4, inputs))
    shapes /= shapes.mean(axis=1, keepdims=True)
    level = rng.permutation(np.geomspace(4.0, 80.0, n))
    rate = shapes[np.arange(n) % 4] * level[:, None]
    return rate, rng.poisson(rate).astype(float)


def test_flat_frames_keep_their_level_and_peaky_frames_score_as_before():
    rate, ref = _level_route()
    m = pipeline.make_map(ref, model="template")
    assert models.compression_strength(ref) == 0.0
    assert m.network.params["level"] > 0 and m.calibration["place_offset"].shape == (len(ref),)
    flat_only = pipeline.make_map(ref, model="template", level=0.0)
    assert "level" not in flat_only.network.params and "place_offset" not in flat_only.calibration
    q = np.random.default_rng(1).poisson(rate).astype(float)  # a second traverse at the same pace
    def recall(mm):
        return float(np.mean(pipeline.scores(mm, pipeline.responses(mm, q, "chip")).argmax(axis=1) == np.arange(len(q))))
    assert recall(m) >= recall(flat_only) + 0.2, (recall(m), recall(flat_only))
    # peaky frames: no level part, the map is the one the level-free model makes
    rng = np.random.default_rng(0)
    counts = np.rint(np.clip(rng.gamma(0.25, 20.0, size=(40, 49)), 0, 255))  # as peaky as Brisbane's
    assert models.compression_strength(counts) == 1.0
    peaky = pipeline.make_map(counts, model="template")
    assert "level" not in peaky.network.params and "place_offset" not in peaky.calibration
    same = pipeline.make_map(counts, model="template", level=0.0)
    for a, b in zip(peaky.chip.layers, same.chip.layers):
        np.testing.assert_array_equal(a.w, b.w)


def test_a_level_keeping_map_round_trips_and_extends_with_its_offsets():
    rate, ref = _level_route(n=40)
    m30 = pipeline.make_map(ref[:30], model="template")
    back = mapfile.loads(mapfile.dumps(m30))
    np.testing.assert_array_equal(back.calibration["place_offset"], m30.calibration["place_offset"])
    assert back.network.params["level_scale"] == m30.network.params["level_scale"]
    np.testing.assert_allclose(pipeline.scores(back, pipeline.responses(back, ref[:30])),
                               pipeline.scores(m30, pipeline.responses(m30, ref[:30])))
    ext = pipeline.extend_map(m30, ref[30:])
    off = ext.calibration["place_offset"]
    assert off.shape == (40,)
    np.testing.assert_array_equal(off[:30], m30.calibration["place_offset"])
    full = pipeline.make_map(ref, model="template")  # the new offsets are those the new places get at training
    ratio = off[30:] / full.calibration["place_offset"][30:]
    assert np.all(ratio > 0) and np.ptp(np.log(ratio)) < 0.05
    q = np.random.default_rng(1).poisson(rate).astype(float)
    def recall(mm):
        return float(np.mean(pipeline.scores(mm, pipeline.responses(mm, q)).argmax(axis=1) == np.arange(len(q))))
    assert recall(ext) >= recall(full) - 0.05 and recall(ext) > recall(pipeline.make_map(ref, model="template", level=0.0)) + 0.2


def test_eval_brings_demo_png_frames_back_to_the_maps_units(template_route, tmp_path):
    """demo-data's PNG frames are event counts x 8 (8-bit) beside a map made from the counts:
    lensd eval divides them by the map's recorded frame scale, so a map that keeps the level
    sees its own units (without it the quick start's LENS fell below SAD: 0.564 vs 0.723)."""
    from lensd.cli import evaluate as cli_evaluate
    from lensd.core.frontend import FrontEnd
    from lensd.io import synth
    from lensd.maps.evaluate import frame_scale

    d, m, pair = template_route
    assert m.training["frame_scale"] == synth.FRAME_SCALE and frame_scale(m) == 8.0
    synth.write_route(pair, tmp_path)
    got = cli_evaluate._input_counts(m, tmp_path / "query", tmp_path / "query.csv")
    raw = synth.input_frames(pair.query, pair.config, FrontEnd.from_preprocessing(m.preprocessing))
    raw = raw.reshape(len(raw), -1).astype(float)
    unsaturated = raw * synth.FRAME_SCALE < 255
    np.testing.assert_allclose(got[unsaturated], raw[unsaturated])
    m2 = mapfile.load(d / "a.lensmap")
    m2.training["frame_scale"] = "x"
    assert frame_scale(m2) == 1.0  # a damaged value reads as the frames' own units
