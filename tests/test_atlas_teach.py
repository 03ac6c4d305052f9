"""Atlases from events: ``train --events``, ``map extend`` and the daemon's teach make one
when the route does not fit one chip (or on request); every atlas loads and passes
``lensd map check``, each segment trained and calibrated on its own stretch of the drive."""
from __future__ import annotations

import numpy as np
import pytest

from lensd.cli import main as cli
from lensd.io import atlas as atlasfile
from lensd.io import mapfile, synth
from lensd.io.recording import EventRecorder
from lensd.maps import pipeline
from lensd.teach import build as teach


def _record(path, events):
    with EventRecorder(path) as rec:
        for i in range(0, len(events), 200_000):
            rec.append(events[i : i + 200_000])


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 20 s synthetic route: its reference drive (20 places a second apart) with positions."""
    d = tmp_path_factory.mktemp("atlasdrive")
    pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=20.0))
    _record(d / "reference.npy", pair.reference.events)
    (d / "reference_positions.csv").write_text(synth.positions_csv(pair.reference))
    return d, pair


def _check_passes(path, capsys) -> str:
    capsys.readouterr()
    assert cli.main(["map", "check", str(path)]) == 0
    return capsys.readouterr().out


# --- train --events ---------------------------------------------------------------------------

def test_train_events_writes_an_atlas_on_request(drive, tmp_path, capsys):
    d, pair = drive
    ref, rp = d / "reference.npy", d / "reference_positions.csv"
    single = tmp_path / "single.lensmap"
    assert cli.main(["train", "--events", str(ref), "--positions", str(rp), "--sequence-length", "3",
                     "--out", str(single), "--quiet"]) == 0
    out = tmp_path / "route.lensmap"
    assert cli.main(["train", "--events", str(ref), "--positions", str(rp), "--sequence-length", "3",
                     "--segment-places", "12", "--overlap", "6", "--out", str(out), "--quiet"]) == 0
    said = capsys.readouterr().out
    assert not out.exists() and "atlas" in said and "3 segments" in said and "route.lensatlas" in said
    at = atlasfile.load(tmp_path / "route.lensatlas")
    assert at.places == 20 and at.overlap == 6 and [(s.first, s.places) for s in at.segments] == [(0, 12), (6, 12), (8, 12)]
    whole = mapfile.load(single)
    for k, s in enumerate(at.segments):
        m = s.map
        # the places keep their names and positions, numbered from 0 in the segment
        assert [p.index for p in m.places] == list(range(s.places))
        assert [p.name for p in m.places] == [p.name for p in whole.places[s.first : s.stop]]
        assert [p.position for p in m.places] == [p.position for p in whole.places[s.first : s.stop]]
        assert m.training["atlas_segment"] == k and m.training["atlas_first"] == s.first
        assert m.training["places_from"] == {"kind": "time", "spacing": 1.0}
        assert [r["name"] for r in m.training["recordings"]] == ["reference.npy"]
        # calibrated on its own stretch: one device bin per place of the segment
        assert len(m.calibration["place_activity"]) == s.places
    # the calibration is the chip's on the segment's own events, its first bin its first place's
    s1 = at.segments[1]
    drv = teach.read_drive(str(ref), s1.map.preprocessing)
    lo, hi = drv.t0 + s1.first * 1_000_000, drv.t0 + s1.stop * 1_000_000
    sel = (drv.t >= lo) & (drv.t < hi)
    from lensd.core.chip import run_events

    r = run_events(s1.map.chip, drv.t[sel] - lo, drv.idx[sel], s1.places, drv.bin_us)
    assert np.allclose(s1.map.calibration["place_activity"], r.sum(axis=1))
    assert "segment 2 (atlas places 8..19)" in _check_passes(tmp_path / "route.lensatlas", capsys)


def test_train_events_makes_an_atlas_by_itself_when_the_route_does_not_fit(drive, tmp_path, capsys, monkeypatch):
    d, _ = drive
    ref = d / "reference.npy"
    # 1000 places (one every 20 ms) do not fit one chip with the template kind's 100 inputs
    tau = teach.read_taught(str(ref), every_s=0.02, sequence_length=3)
    assert tau.bins.n == 1000 and not teach.whole_fits(tau, "template")
    assert teach.whole_fits(teach.read_taught(str(ref), sequence_length=3), "template")
    # the whole path, with a chip that holds 12 places (a real one holds 768: slow to calibrate)
    monkeypatch.setattr(teach, "whole_fits", lambda tau, model, features="auto": tau.bins.n <= 12)
    monkeypatch.setattr(teach, "segment_capacity", lambda tau, model, features="auto": 12)
    out = tmp_path / "auto.lensmap"
    assert cli.main(["train", "--events", str(ref), "--sequence-length", "3", "--out", str(out), "--quiet"]) == 0
    cap = capsys.readouterr()
    assert "20 places do not fit on one Speck2f (at most 12" in cap.err and "writing an atlas" in cap.err
    at = atlasfile.load(tmp_path / "auto.lensatlas")
    assert at.places == 20 and at.overlap == 8 and max(s.places for s in at.segments) == 12
    assert all(s.map.kind == "template" for s in at.segments)
    _check_passes(tmp_path / "auto.lensatlas", capsys)


def test_an_stdp_atlas_sizes_each_segments_features_for_its_places(drive):
    d, _ = drive
    from lensd.core import chip as chipmod
    from lensd.core.network import TrainConfig

    at, rep = teach.build_route(str(d / "reference.npy"), model="stdp", sequence_length=3, segment_places=14,
                                cfg=TrainConfig(seed=0, epochs_feat=2, epochs_out=4))
    assert isinstance(at, atlasfile.Atlas) and rep["segments"] == len(at.segments) == 2
    for s in at.segments:
        assert s.map.shape[1] == chipmod.max_features(s.map.shape[0], s.places, s.map.preprocessing)
        assert chipmod.check_chip_fit(s.map.chip, s.map.preprocessing).fits
    atlasfile.loads(atlasfile.dumps(at))


def test_atlas_requests_that_cannot_work_are_refused(drive):
    d, _ = drive
    with pytest.raises(teach.TeachError, match="cannot overlap by 8"):
        teach.build_route(str(d / "reference.npy"), model="template", sequence_length=3, segment_places=8)
    with pytest.raises(teach.TeachError, match="less than two sequence windows"):
        teach.build_route(str(d / "reference.npy"), model="template", sequence_length=3, segment_places=12, overlap=5)


# --- the daemon's teach -------------------------------------------------------------------------

def test_a_teach_too_long_for_one_segment_builds_validates_and_loads_an_atlas(teach_route, tmp_path, capsys):
    """A short drive forced into segments of 10 places (``segment_places``): the daemon
    writes NAME.lensatlas into map.dir, loads it (segment 0 on the chip) and says so."""
    from helpers import Collector, connect_when_up, map_events, places, start_teaching_daemon, stop, teach

    d, map_a, _ = teach_route
    p, port, maps = start_teaching_daemon(d, tmp_path)
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 1)
            for bad in ("1", "x", "100001"):
                said = teach(bus, "start", segment_places=bad)
                assert isinstance(said, str) and "segment_places must be" in said, said
            assert "does not go with extend" in teach(bus, "start", segment_places="10", extend="1")
            assert teach(bus, "status")["state"] == "idle"
            assert teach(bus, "start", name="long", segment_places="10")["state"] == "recording"
            n0 = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n0 + 16)
            teach(bus, "stop")

            def ended(g):
                return [m for m in map_events(g) if m["event"] in ("teach_built", "teach_failed")]

            assert c.wait(ended, timeout=60)
            done = ended(c.got)[0]
            assert done["event"] == "teach_built", done
            t = done["teach"]
            assert t["segments"] >= 2 and t["atlas_id"] and t["file"].endswith("long.lensatlas")
            assert c.wait(lambda g: any(m.get("atlas_id") == t["atlas_id"] for m in places(g)), timeout=30)
            st = teach(bus, "status")
            assert st["state"] == "done" and st["loaded"] is True and st["segments"] == t["segments"]
            loaded = [m for m in map_events(c.got) if m["event"] == "loaded"]
            assert loaded[-1]["map"]["atlas_id"] == t["atlas_id"] and loaded[-1]["map_id"] == done["map_id"]
            # an atlas serving: extend has nothing to grow
            assert "an atlas is serving" in teach(bus, "start", extend="1")
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out[-3000:]
    at = atlasfile.load(maps / "long.lensatlas")
    assert at.atlas_id == t["atlas_id"] and len(at.segments) == t["segments"] and at.places == t["places"]
    assert max(s.places for s in at.segments) <= 10 and at.overlap == 8  # the serving map's L = 3: 2 L + 2
    assert at.segments[0].map.kind == mapfile.load(d / "a.lensmap").kind
    assert sorted(x.name for x in maps.iterdir()) == ["long.lensatlas"]  # no temporary left
    _check_passes(maps / "long.lensatlas", capsys)


# --- map extend ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def halves(drive):
    """The reference drive as two recordings: its first 12 s and the 8 s after them."""
    d, pair = drive
    ev = pair.reference.events
    t = ev["t"] - (int(ev["t"][0]) // 1_000_000) * 1_000_000
    _record(d / "first.npy", ev[t < 12_000_000])
    _record(d / "rest.npy", ev[t >= 12_000_000])
    return d / "first.npy", d / "rest.npy"


def test_map_extend_cuts_the_extended_map_into_segments_calibrated_exactly(halves):
    from lensd.core.network import TrainConfig

    first, rest = halves
    m, _ = teach.build_map(str(first), model="stdp", sequence_length=3, cfg=TrainConfig(seed=0, epochs_feat=2, epochs_out=4))
    kw = dict(experiences="off", earlier=[str(first)])
    full, _ = teach.extend(m, str(rest), **kw)  # fits: one map, the reference for the cut
    at, rep = teach.extend(m, str(rest), segment_places=12, overlap=8, **kw)
    assert isinstance(at, atlasfile.Atlas) and rep["segments"] == len(at.segments) >= 2
    assert rep["segments_activity"] == "measured" and rep["old_rows_unchanged"] is True
    assert at.places == full.shape[2] == 20 and rep["recalibrated_on"] == "all drives"
    drives = [teach.read_drive(str(f), m.preprocessing) for f in (first, rest)]
    resp = np.vstack([dr.chip_responses(full) for dr in drives])  # one device bin per place, both drives
    assert len(resp) == 20
    for s in at.segments:
        a, b = s.first, s.stop
        # the place layer's rows of the segment's places, every other layer as it is
        assert np.array_equal(s.map.chip.w_out, full.chip.w_out[a:b]) and np.array_equal(s.map.chip.w_feat, full.chip.w_feat)
        for key in ("place_mean", "place_std", "float_place_mean", "float_place_std"):
            assert np.array_equal(s.map.calibration[key], full.calibration[key][a:b])
        # the place-layer totals the segment has on the chip: its own neurons' at its own places
        assert np.allclose(s.map.calibration["place_activity"], resp[a:b, a:b].sum(axis=1))
        assert [p.name for p in s.map.places] == [p.name for p in full.places[a:b]]
    atlasfile.loads(atlasfile.dumps(at))
    # without the earlier drive: the old places' totals are estimated, and the report says so
    est, rep2 = teach.extend(m, str(rest), segment_places=12, overlap=8, experiences="off", earlier=None)
    assert rep2["segments_activity"] == "estimated"
    # a drive that adds experiences cannot be cut: refused saying why
    with pytest.raises(teach.TeachError, match="cannot be cut into atlas segments"):
        teach.extend(full, str(first), segment_places=12, overlap=8, earlier=[str(first), str(rest)])


def test_lensd_map_extend_writes_an_atlas_when_the_result_does_not_fit(halves, tmp_path, capsys, monkeypatch):
    first, rest = halves
    mp = tmp_path / "first.lensmap"
    assert cli.main(["train", "--events", str(first), "--sequence-length", "3", "--out", str(mp), "--quiet"]) == 0
    # a chip that holds 14 places of this map's layers (a real one holds 768)
    real = pipeline.place_fit

    class Full:
        fits, problems = False, ["too many places"]

    monkeypatch.setattr(pipeline, "place_fit", lambda m, p: real(m, p) if p <= 14 else Full())
    out = tmp_path / "grown.lensmap"
    assert cli.main(["map", "extend", str(mp), "--events", str(rest), "--experiences", "off", "--out", str(out),
                     "--quiet"]) == 0
    cap = capsys.readouterr()
    assert "12 + 8 places do not fit on one Speck2f" in cap.err and "writing an atlas" in cap.err
    assert "old neurons' weights unchanged" in cap.out and "grown.lensatlas" in cap.out and not out.exists()
    at = atlasfile.load(tmp_path / "grown.lensatlas")
    assert at.places == 20 and max(s.places for s in at.segments) == 14 and at.overlap == 8
    assert all(s.map.kind == "template" for s in at.segments)
    monkeypatch.setattr(pipeline, "place_fit", real)
    _check_passes(tmp_path / "grown.lensatlas", capsys)
    # an atlas is not extended: said, nothing written
    assert cli.main(["map", "extend", str(tmp_path / "grown.lensatlas"), "--events", str(rest),
                     "--out", str(tmp_path / "again.lensmap")]) == 2
    assert "is an atlas" in capsys.readouterr().err and not (tmp_path / "again.lensmap").exists()
