"""Teach and repeat: recording, positions, places from events, eval from positions, extend."""
from __future__ import annotations

import hashlib
import json
import math
import tracemalloc

import numpy as np
import pytest
from helpers import events_for, sensor_map

from lensd.cli import main as cli
from lensd.core.events import EVENT_DTYPE, EventError, slice_time
from lensd.core.network import TrainConfig
from lensd.devices.sim import SimDevice, source_from_events
from lensd.io import mapfile, synth
from lensd.io.eventfiles import read_events
from lensd.io.recording import HEADER_BYTES, EventRecorder, iter_event_chunks, open_events
from lensd.maps import pipeline
from lensd.teach import build as teach
from lensd.teach import route


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def random_events(n, t_span_us, seed=0, size=(128, 128)):
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, t_span_us, n))
    ev["x"] = rng.integers(0, size[0], n)
    ev["y"] = rng.integers(0, size[1], n)
    ev["p"] = rng.integers(0, 2, n)
    return ev


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 20 s synthetic route: both traverses as recordings with positions CSVs."""
    d = tmp_path_factory.mktemp("drive")
    pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=20.0))
    for name, trav in (("reference", pair.reference), ("query", pair.query)):
        with EventRecorder(d / f"{name}.npy") as rec:
            for i in range(0, len(trav.events), 200_000):
                rec.append(trav.events[i : i + 200_000])
        (d / f"{name}_positions.csv").write_text(synth.positions_csv(trav))
    return d, pair


# --- recording ----------------------------------------------------------------------------------

def test_sim_device_records_its_sensor_events_bit_exact(tmp_path):
    ev = random_events(50_000, 3_000_000, seed=1)
    clock = FakeClock()
    dev = SimDevice(source_from_events(ev, loop=False), speed=1.0, clock=clock)
    path = tmp_path / "rec.npy"
    with EventRecorder(path) as rec:
        dev.set_event_tap(rec)  # no map loaded: recording only
        while not dev.finished:
            clock.t += 0.37
            dev.read(0.0)
    back = np.load(path)  # numpy reads the layout as it is
    assert back.dtype == EVENT_DTYPE and np.array_equal(back, ev)  # source starts at 0 s: same times
    assert np.array_equal(read_events(path), ev)
    assert np.array_equal(np.concatenate(list(iter_event_chunks(path, 7_001))), ev)


def test_the_tap_sees_what_the_map_runs_on_and_stops(tmp_path):

    m, counts = sensor_map()
    ev = events_for(counts, m.preprocessing)
    got = []
    clock = FakeClock()
    dev = SimDevice(source_from_events(ev, loop=False), clock=clock)
    dev.load_map(m)
    dev.set_event_tap(got.append)
    clock.t += 2.0
    spikes, _ = dev.read(0.0)
    dev.set_event_tap(None)
    clock.t += 10.0
    dev.read(0.0)
    seen = np.concatenate(got)
    assert np.array_equal(seen, slice_time(ev, 0, 2_000_000))
    assert len(spikes) > 0  # localising went on meanwhile


def test_recording_memory_stays_bounded_over_a_long_source(tmp_path):
    chunk = random_events(20_000, 100_000, seed=2)

    def record(n_chunks):
        path = tmp_path / f"long{n_chunks}.npy"
        tracemalloc.start()
        with EventRecorder(path) as rec:
            for k in range(n_chunks):
                c = chunk.copy()
                c["t"] += k * 100_000
                rec.append(c)
                del c
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return peak, path

    short_peak, _ = record(10)
    long_peak, path = record(200)  # 4 M events, 52 MB on disk
    assert path.stat().st_size == HEADER_BYTES + 200 * chunk.nbytes
    assert len(open_events(path)) == 200 * len(chunk)
    # memory does not grow with the length of the recording: a few chunks at most
    assert long_peak < 4 * chunk.nbytes
    assert long_peak < short_peak + chunk.nbytes


def test_recorder_refuses_disorder_and_appends_after_a_crash(tmp_path):
    path = tmp_path / "r.npy"
    ev = random_events(1000, 1_000_000, seed=3)
    rec = EventRecorder(path)
    rec.append(ev[:500])
    with pytest.raises(EventError, match="out of time order"):
        rec.append(ev[:10])
    rec._f.write(b"\x01" * 20)  # a chunk cut off by a crash: past the header's count
    rec._f.flush()
    assert np.array_equal(np.load(path), ev[:500])
    with EventRecorder(path, append=True) as rec2:
        rec2.append(ev[500:])
    assert np.array_equal(np.load(path), ev)
    with pytest.raises(EventError, match=r"\.npy"):
        EventRecorder(tmp_path / "r.npz")


# --- positions and places -------------------------------------------------------------------

def test_positions_csv_local_and_geographic():
    tr = route.parse_positions("t,x,y\n0,0,0\n1,3,4\n2,3,4\n")
    assert tr.distance[-1] == pytest.approx(5.0)
    assert np.allclose(tr.at([500_000]), [[1.5, 2.0]])
    # 0.001 deg of latitude is ~111.2 m north; longitude shrinks with cos(lat)
    geo = route.parse_positions("time,lat,lon\n0,-27.0,153.0\n10,-26.999,153.0\n20,-26.999,153.001\n")
    assert geo.origin == (-27.0, 153.0)
    assert geo.xy[1] == pytest.approx([0.0, 111.195], abs=0.01)
    assert geo.xy[2, 0] - geo.xy[1, 0] == pytest.approx(111.195 * math.cos(math.radians(-27.0)), rel=1e-3)
    fixed = route.parse_positions("t_us,latitude,longitude\n0,-26.999,153.0\n5,-26.998,153.0\n", origin=(-27.0, 153.0))
    assert fixed.t.tolist() == [0, 5] and fixed.xy[0, 1] == pytest.approx(111.195, abs=0.01)
    with pytest.raises(route.PositionsError, match="line 3"):
        route.parse_positions("t,x,y\n0,0,0\n1,a,4\n")
    with pytest.raises(route.PositionsError, match="at least 2"):
        route.parse_positions("t,x,y\n0,0,0\n")
    with pytest.raises(route.PositionsError, match="x,y or lat,lon"):
        route.parse_positions("t,east,north\n0,0,0\n1,1,1\n")


def test_wall_clock_positions_move_onto_the_device_clock():
    wall0 = 1_700_000_000.0  # unix seconds
    t_wall = np.array([wall0 + 0.25, wall0 + 1.25, wall0 + 3.5])
    tr = route.Track(np.rint(t_wall * 1e6).astype(np.int64), np.array([[0.0, 0], [1, 0], [2, 0]]))
    assert route.track_clock(tr) == "wall" and route.track_clock(tr, "device") == "device"
    assert route.track_clock(route.Track(np.array([0, 5_000_000]), np.zeros((2, 2)))) == "device"
    a = route.ClockAnchor(wall0, 40_000_000)  # device 40 s was wall0
    dev = route.to_device_clock(tr, a)
    assert dev.t.tolist() == [40_250_000, 41_250_000, 43_500_000] and np.array_equal(dev.xy, tr.xy)
    fast = route.to_device_clock(tr, route.ClockAnchor(wall0, 0, rate=10.0))  # a sim at 10x
    assert fast.t.tolist() == [2_500_000, 12_500_000, 35_000_000]
    route.check_overlap(dev, 43_000_000, 60_000_000)  # shares 43..43.5 s: fine
    with pytest.raises(route.PositionsError, match=r"40\.250\.\.43\.500 s .*wall time 1700000000\.250\.\.1700000003\.500"
                       r".*recording \(50\.000\.\.60\.000 s"):
        route.check_overlap(dev, 50_000_000, 60_000_000, clock="wall", anchor=a)
    with pytest.raises(route.PositionsError, match="--positions-clock wall"):
        route.check_overlap(tr, 0, 60_000_000)  # unix times taken for device time
    with pytest.raises(ValueError, match="auto, device, wall"):
        route.track_clock(tr, "gps")
    with pytest.raises(route.PositionsError, match="rate"):
        route.ClockAnchor(wall0, 0, rate=0.0)


def test_a_recordings_sidecar_anchors_its_clock(tmp_path):
    from lensd.io.recording import sidecar_path, write_sidecar
    from lensd.teach.route import read_anchor

    rec = tmp_path / "r.npy"
    with pytest.raises(route.PositionsError, match=r"r\.npy\.json: no such file: wall-clock positions need"):
        read_anchor(rec)
    write_sidecar(rec, events=3, wall_time_s=None, device_t_us=None)  # no bin seen: no anchor
    with pytest.raises(route.PositionsError, match="no wall_time_s and no device_t_us_at_wall_time"):
        read_anchor(rec)
    write_sidecar(rec, events=3, wall_time_s=1.7e9, device_t_us=12, rate=2.0, device={"backend": "sim"})
    assert read_anchor(rec) == route.ClockAnchor(1.7e9, 12, 2.0)
    meta = json.loads(sidecar_path(rec).read_text())
    assert meta["events"] == 3 and meta["device"] == {"backend": "sim"}


def test_distance_places_make_no_places_while_stopped():
    # 10 m at 1 m/s, a 20 s stop, 10 m more
    t = np.arange(41) * 1_000_000
    x = np.concatenate([np.arange(11), np.full(20, 10.0), 10 + np.arange(1, 11)])
    tr = route.Track(t, np.column_stack([x, np.zeros_like(x)]))
    bins = route.distance_places(tr, 2.0)
    assert bins.n == 10
    assert np.allclose(bins.positions[:, 0], np.arange(1, 20, 2))
    stop = np.argmax(bins.durations_us)  # the place holding the stop lasts the stop
    assert bins.durations_us[stop] >= 20_000_000
    timed = route.time_places(0, 40_000_000, 1.0, tr)
    assert timed.n == 40


def test_place_counts_are_events_per_bin():
    bins = route.PlaceBins(np.array([0, 1_000_000, 3_000_000]), None, "distance", 5.0)
    t = np.array([10, 20, 1_500_000, 2_500_000])
    idx = np.array([0, 0, 1, 1])
    c = route.place_counts(t, idx, 2, bins)
    assert c.tolist() == [[2.0, 0.0], [0.0, 1.0]]  # 2 events in a 2 s place: 1 per second


def test_distance_places_do_not_depend_on_speed(drive):
    d, _ = drive
    pre = mapfile.Preprocessing()
    n = {}
    for name in ("reference", "query"):
        dr = teach.read_drive(d / f"{name}.npy", pre)
        tr = teach.read_positions(d / f"{name}_positions.csv")
        n[name] = (teach.drive_places(dr, tr, every_m=4.0).n, teach.drive_places(dr, tr).n)
    # the query drives the same street at its own pace, with two stops instead of one
    assert n["query"][1] - n["reference"][1] >= 2  # so time places differ by more than 1,
    assert abs(n["reference"][0] - n["query"][0]) <= 1  # distance places do not
    # the same drive at half the speed: twice the time places, the same distance places
    dr = teach.read_drive(d / "reference.npy", pre)
    tr = teach.read_positions(d / "reference_positions.csv")
    slow = teach.Drive(dr.t * 2, dr.idx, dr.t_first * 2, dr.t_last * 2, dr.n_inputs, dr.bin_us)
    slow_tr = route.Track(tr.t * 2, tr.xy)
    assert teach.drive_places(slow, slow_tr).n >= 2 * n["reference"][1] - 1
    assert abs(teach.drive_places(slow, slow_tr, every_m=4.0).n - n["reference"][0]) <= 1


def test_position_truth_within_tolerance():
    places = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    q = np.array([[4.0, 0.0], [100.0, 0.0]])
    gt = route.position_truth(q, places, 3.0)
    assert gt.tolist() == [[0, 1, 0], [0, 0, 0]]
    assert route.default_tolerance_m(places) == pytest.approx(15.0)


# --- train / eval --events ------------------------------------------------------------------

def test_train_and_eval_from_events(drive, tmp_path, capsys):
    d, pair = drive
    ref, q = d / "reference.npy", d / "query.npy"
    rp, qp = d / "reference_positions.csv", d / "query_positions.csv"
    out_t, out_d = tmp_path / "time.lensmap", tmp_path / "dist.lensmap"
    assert cli.main(["train", "--events", str(ref), "--positions", str(rp), "--sequence-length", "3",
                     "--out", str(out_t), "--quiet"]) == 0
    assert cli.main(["train", "--events", str(ref), "--positions", str(rp), "--place-every-m", "4",
                     "--sequence-length", "3", "--out", str(out_d), "--quiet"]) == 0
    capsys.readouterr()
    mt, md = mapfile.load(out_t), mapfile.load(out_d)
    assert mt.shape[2] == pair.reference.n_places
    assert all(p.position is not None for p in mt.places + md.places)
    assert mt.training["places_from"] == {"kind": "time", "spacing": 1.0}
    assert md.training["places_from"] == {"kind": "distance", "spacing": 4.0}
    # time places sit where the synthetic route says the camera was at each bin centre
    err = np.hypot(*(np.array([p.position for p in mt.places]) - pair.reference.place_positions).T)
    assert err.max() < 0.5
    from lensd.core.chip import check_network_fit

    assert check_network_fit(*md.shape, preprocessing=md.preprocessing).fits
    for m_path in (out_t, out_d):
        assert cli.main(["eval", "--map", str(m_path), "--events", str(q), "--positions", str(qp),
                         "--tolerance-m", "8", "--json"]) == 0
        res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert res["tolerance_m"] == 8.0 and res["ground_truth"] == "positions"
        assert res["queries"] == pair.query.n_places
        assert res["lens"]["recall"]["1"] > 0.3  # chance is ~0.1 at +-8 m on a ~150 m route
        assert "sad" not in res and "--reference-events" in res["sad_absent"] and ref.name in res["sad_absent"] and str(ref) not in res["sad_absent"]
    # SAD beside LENS: the map's places rebuilt from its own drive, through its front end
    for m_path, more in ((out_t, []), (out_d, ["--reference-positions", str(rp)])):
        assert cli.main(["eval", "--map", str(m_path), "--events", str(q), "--positions", str(qp), "--tolerance-m", "8",
                         "--reference-events", str(ref), *more, "--json"]) == 0
        got = capsys.readouterr()
        res = json.loads(got.out.strip().splitlines()[-1])
        assert "SAD " in got.err and "sad_absent" not in res
        assert set(res["sad"]) == set(res["lens"]) and res["sad"]["recall"]["1"] > 0.2
    frames = teach.reference_frames(mt, [ref])
    assert frames.shape == (mt.shape[2], mt.shape[0])
    assert np.allclose(frames.sum(axis=1) > 0, True)
    # the wrong drive, or distance places without positions: says why
    assert cli.main(["eval", "--map", str(out_t), "--events", str(q), "--positions", str(qp),
                     "--reference-events", str(q)]) == 65
    assert f"make {pair.query.n_places} places, the map has {mt.shape[2]}" in capsys.readouterr().err
    assert cli.main(["eval", "--map", str(out_d), "--events", str(q), "--positions", str(qp),
                     "--reference-events", str(ref)]) == 65
    assert "--reference-positions" in capsys.readouterr().err
    # no positions, no truth: says why
    assert cli.main(["eval", "--map", str(out_t), "--events", str(q)]) == 2
    assert "--positions" in capsys.readouterr().err


def test_positions_on_the_wall_clock_train_eval_and_extend(drive, tmp_path, capsys):
    from lensd.io.recording import write_sidecar

    d, pair = drive
    ref, q = tmp_path / "reference.npy", tmp_path / "query.npy"
    ref.symlink_to(d / "reference.npy")
    q.symlink_to(d / "query.npy")
    wall0 = 1_700_000_123.25  # device time 0 of both recordings (their sidecars say so)

    def wall_csv(name):
        tr = teach.read_positions(d / f"{name}_positions.csv")
        out = tmp_path / f"{name}_wall.csv"
        out.write_text(route.Track(tr.t + int(wall0 * 1e6), tr.xy).to_csv())
        return out

    rp, qp = wall_csv("reference"), wall_csv("query")
    args = ["train", "--events", str(ref), "--sequence-length", "3", "--quiet"]
    # unix times without the recording's anchor: says which file is missing
    assert cli.main(args + ["--positions", str(rp), "--out", str(tmp_path / "x.lensmap")]) == 65
    assert "reference.npy.json: no such file" in capsys.readouterr().err
    # taken for device time: the spans do not overlap, and the message says both
    assert cli.main(args + ["--positions", str(rp), "--positions-clock", "device", "--out", str(tmp_path / "x.lensmap")]) == 65
    err = capsys.readouterr().err
    assert "do not overlap the recording" in err and "1700000123.250" in err and "--positions-clock wall" in err
    for rec in (ref, q):
        write_sidecar(rec, events=len(open_events(rec)), wall_time_s=wall0, device_t_us=0)
    # an anchor an hour off: converted, still no overlap, said with the wall span
    write_sidecar(tmp_path / "late.npy", events=0, wall_time_s=wall0 + 3600, device_t_us=0)
    (tmp_path / "late.npy").symlink_to(d / "reference.npy")
    assert cli.main(["train", "--events", str(tmp_path / "late.npy"), "--positions", str(rp), "--quiet",
                     "--out", str(tmp_path / "x.lensmap")]) == 65
    assert "converted from wall time" in capsys.readouterr().err
    # auto and wall both read the unix times; the map is the one device-clock positions make
    wall_map, dev_map = tmp_path / "wall.lensmap", tmp_path / "dev.lensmap"
    assert cli.main(args + ["--positions", str(rp), "--out", str(wall_map)]) == 0
    assert cli.main(args + ["--positions", str(d / "reference_positions.csv"), "--positions-clock", "device",
                            "--out", str(dev_map)]) == 0
    mw, md = mapfile.load(wall_map), mapfile.load(dev_map)
    assert [p.position for p in mw.places] == [p.position for p in md.places]
    assert np.array_equal(mw.chip.w_out, md.chip.w_out)
    capsys.readouterr()
    res = {}
    for name, pos, clock in (("wall", qp, "wall"), ("device", d / "query_positions.csv", "auto")):
        assert cli.main(["eval", "--map", str(wall_map), "--events", str(q), "--positions", str(pos),
                         "--positions-clock", clock, "--tolerance-m", "8", "--json"]) == 0
        res[name] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["wall"]["lens"] == res["device"]["lens"] and res["wall"]["queries"] == pair.query.n_places
    # map extend reads the new drive's unix-time positions through its own sidecar
    assert cli.main(["map", "extend", str(wall_map), "--events", str(q), "--positions", str(qp), "--place-every-m", "4",
                     "--out", str(tmp_path / "ext.lensmap"), "--quiet"]) == 0
    ext = mapfile.load(tmp_path / "ext.lensmap")
    assert all(p.position is not None for p in ext.places) and ext.shape[2] > mw.shape[2]


def test_train_from_events_refuses_a_drive_that_is_too_short(tmp_path, capsys):
    ev = random_events(5000, 2_500_000, seed=4)
    p = tmp_path / "short.npy"
    with EventRecorder(p) as rec:
        rec.append(ev)
    assert cli.main(["train", "--events", str(p), "--out", str(tmp_path / "x.lensmap"), "--quiet"]) == 65
    assert "too short" in capsys.readouterr().err
    assert not (tmp_path / "x.lensmap").exists()


# --- extend ---------------------------------------------------------------------------------

def test_extend_keeps_old_places_bit_identical_and_adds_new_ones(drive, tmp_path, capsys):
    d, pair = drive
    ev = open_events(d / "reference.npy")
    half = 10_000_000
    tr = teach.read_positions(d / "reference_positions.csv")
    head = tmp_path / "head.npy"
    with EventRecorder(head) as rec:
        rec.append(np.array(slice_time(ev, 0, half)))
    part, _ = teach.build_map(head, track=tr, sequence_length=3)
    # issue 19: a file name and a content hash, never the teaching machine's path
    assert part.training["recordings"] == [{"name": "head.npy", "sha256": hashlib.sha256(head.read_bytes()).hexdigest()}]
    assert str(tmp_path) not in json.dumps(part.training)
    first = tmp_path / "first.lensmap"
    mapfile.save(part, first)
    rest = tmp_path / "rest.npy"
    with EventRecorder(rest) as rec:
        rec.append(np.array(slice_time(ev, half, 1 << 62)))
    out = tmp_path / "both.lensmap"
    assert cli.main(["map", "extend", str(first), "--events", str(rest), "--positions",
                     str(d / "reference_positions.csv"), "--out", str(out), "--quiet"]) == 0
    said = capsys.readouterr().out
    assert "unchanged" in said and "recalibrated on all drives" in said  # the map names its recording
    ext = mapfile.load(out)
    assert [r["name"] for r in ext.training["recordings"]] == ["head.npy", "rest.npy"]
    assert str(tmp_path) not in json.dumps(ext.training)
    head.write_bytes(head.read_bytes()[:-8] + b"\0" * 8)  # same name, other content: not the drive the map names
    assert teach.earlier_recordings(part, [tmp_path]) is None
    assert ext.training["calibration_bins"] == 20
    est, rep = teach.extend(part, rest, earlier=None)  # without the earlier drive: estimated
    assert rep["recalibrated_on"].startswith("the new drive") and np.array_equal(est.chip.w_out, ext.chip.w_out)
    n = part.shape[2]
    assert ext.shape[:2] == part.shape[:2] and ext.shape[2] == pair.reference.n_places
    for a, b in ((ext.network.w_feat, part.network.w_feat), (ext.chip.w_feat, part.chip.w_feat),
                 (ext.network.w_out[:n], part.network.w_out), (ext.chip.w_out[:n], part.chip.w_out),
                 (ext.network.thr_out[:n], part.network.thr_out), (ext.chip.thr_out[:n], part.chip.thr_out)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert ext.chip.scale_out == part.chip.scale_out and ext.chip.thr_feat.tolist() == part.chip.thr_feat.tolist()
    assert [p.index for p in ext.places] == list(range(ext.shape[2]))
    assert ext.places[:n] == part.places
    assert ext.places[n].position[0] > ext.places[n - 1].position[0] - 1.0  # the route goes on
    assert not np.array_equal(ext.chip.w_out[n:], np.zeros_like(ext.chip.w_out[n:]))  # new ones learnt
    assert ext.training["extended"][0]["from_map"] == part.map_id


def test_extend_refuses_saying_how_many_places_fit():
    rng = np.random.default_rng(0)
    counts = rng.poisson(20 * rng.gamma(2.0, 0.5, (6, 100))).astype(float)
    m = pipeline.make_map(counts, TrainConfig(features=256, epochs_feat=4, epochs_out=8),
                          preprocessing=mapfile.Preprocessing())
    most = pipeline.max_places(*m.shape[:2], m.preprocessing)
    assert most >= 6
    from lensd.core.chip import check_network_fit

    assert check_network_fit(m.shape[0], m.shape[1], most, m.preprocessing).fits
    assert not check_network_fit(m.shape[0], m.shape[1], most + 1, m.preprocessing).fits
    new = np.tile(counts, (-(-(most - 5) // 6), 1))[: most - 5]
    with pytest.raises(pipeline.ExtendError, match=f"at most {most} places fit \\({most - 6} new\\)"):
        pipeline.extend_map(m, new)
    ok = pipeline.extend_map(m, new[: most - 6])
    assert ok.shape[2] == most


def test_lensd_record_from_the_sim_device(tmp_path, capsys):
    from lensd.io.eventfiles import write_events_npz

    ev = random_events(20_000, 2_000_000, seed=6)
    src = tmp_path / "src.npz"
    write_events_npz(src, ev)
    out = tmp_path / "rec.npy"
    args = ["record", "--device", "sim", "--source", "events", "--source-path", str(src), "--speed", "100", "--out", str(out)]
    assert cli.main(args) == 0
    assert np.array_equal(np.load(out), ev)
    meta = json.loads((tmp_path / "rec.npy.json").read_text())
    assert meta["events"] == len(ev) and meta["device"]["backend"] == "sim"
    # issue 19: appending to a software-Speck recording failed ("events out of time order": its
    # clock restarts at 0); it continues the device time from the next whole second instead
    assert cli.main(args + ["--append"]) == 0
    assert "device clock restarted" in capsys.readouterr().err
    both = np.load(out)
    assert len(both) == 2 * len(ev) and np.array_equal(both[: len(ev)], ev)
    shift = (int(ev["t"][-1]) // 1_000_000 + 1) * 1_000_000
    assert np.array_equal(both["t"][len(ev):], ev["t"] + shift) and np.all(np.diff(both["t"]) >= 0)
    assert np.array_equal(both[["x", "y", "p"]][len(ev):], ev[["x", "y", "p"]])
    meta = json.loads((tmp_path / "rec.npy.json").read_text())
    assert meta["events"] == 2 * len(ev)
    # issue 19: into a directory that does not exist: refused like train (2), nothing created
    missing = tmp_path / "no" / "such" / "dir" / "x.npy"
    assert cli.main(args[:-1] + [str(missing)]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "no").exists()


# --- extend a template map ---------------------------------------------------------------------

def test_template_map_extended_keeps_old_rows_and_round_trips(drive, tmp_path, capsys):
    from lensd.core import chip as chipmod
    from lensd.core import matching

    d, _ = drive
    ev = open_events(d / "reference.npy")
    half = 10_000_000
    head, rest = tmp_path / "head.npy", tmp_path / "rest.npy"
    for path, lo, hi in ((head, 0, half), (rest, half, 1 << 62)):
        with EventRecorder(path) as rec:
            rec.append(np.array(slice_time(ev, lo, hi)))
    part, _ = teach.build_map(head, every_s=1.0, sequence_length=3, model="template")
    assert part.kind == "template"
    first, out = tmp_path / "first.lensmap", tmp_path / "both.lensmap"
    mapfile.save(part, first)
    assert cli.main(["map", "extend", str(first), "--events", str(rest), "--out", str(out), "--quiet"]) == 0
    said = capsys.readouterr().out
    assert "unchanged" in said and "recalibrated on all drives" in said
    ext = mapfile.load(out)
    n, total = part.shape[2], ext.shape[2]
    assert ext.kind == "template" and total > n and ext.shape[:2] == part.shape[:2]
    assert pipeline.old_rows_unchanged(part, ext)
    for a, b in zip(part.chip.layers, ext.chip.layers):  # the feature layers whole, the place layer's old rows
        assert a.name == b.name and a.scale == b.scale and b.w.dtype == a.w.dtype
        assert np.array_equal(b.w[: len(a.w)], a.w) and np.array_equal(b.thr[: len(a.thr)], a.thr)
    assert [len(l.w) for l in ext.chip.layers[:-1]] == [len(l.w) for l in part.chip.layers[:-1]]
    assert ext.network.params["strength"] == part.network.params["strength"]  # compression kept
    assert not np.array_equal(ext.chip.layers[-1].w[n:], np.zeros_like(ext.chip.layers[-1].w[n:]))
    assert ext.matching == part.matching and ext.training["extended"][-1]["old_activity"] == "measured"
    # the file format: saving the loaded map again gives the same bytes; the fit check passes
    again = tmp_path / "again.lensmap"
    mapfile.save(ext, again)
    assert again.read_bytes() == out.read_bytes()
    assert chipmod.check_chip_fit(ext.chip, ext.preprocessing).fits
    # the matcher's gate: every bin calibrated, the old bins' totals raised by the new neurons
    act, act0 = ext.calibration["place_activity"], part.calibration["place_activity"]
    assert len(act) == total and len(ext.calibration["float_place_activity"]) == total
    assert np.all(act[:n] >= act0) and act[:n].sum() > act0.sum()
    gate, usable = matching.activity_gate(act)
    assert usable is not None and len(usable) == total and usable.sum() >= total // 2
    assert gate > matching.activity_gate(act0)[0]  # query totals include the new neurons: so does the gate
    q = teach.read_drive(d / "query.npy", ext.preprocessing)
    resp = q.chip_responses(ext)
    got = pipeline.online_matches(pipeline.scores(ext, resp), 3, matcher=matching.matcher_for_map(ext),
                                  activity=resp.sum(axis=1))
    assert len(got) == len(resp) and {int(g.place) for g in got} & set(range(n, total))  # new places are answers
    # without the earlier drive: the same weights, the old bins' totals estimated
    est, rep = teach.extend(part, rest, earlier=None)
    assert rep["recalibrated_on"].startswith("the new drive")
    assert est.training["extended"][-1]["old_activity"] == "estimated"
    assert all(np.array_equal(a.w, b.w) for a, b in zip(est.chip.layers, ext.chip.layers))


def test_template_extend_refuses_saying_how_many_places_fit():
    rng = np.random.default_rng(0)
    counts = rng.poisson(20 * rng.gamma(2.0, 0.5, (6, 100))).astype(float)
    m = pipeline.make_map(counts, preprocessing=mapfile.Preprocessing(), model="template")
    most = pipeline.max_places(*m.shape[:2], m.preprocessing, fits=lambda p: pipeline.place_fit(m, p).fits)
    assert 6 <= most < 1 << 16
    assert pipeline.place_fit(m, most).fits and not pipeline.place_fit(m, most + 1).fits
    new = np.tile(counts, (-(-(most - 5) // 6), 1))[: most - 5]
    with pytest.raises(pipeline.ExtendError, match=f"at most {most} places fit \\({most - 6} new\\)"):
        pipeline.extend_map(m, new)
    ok = pipeline.extend_map(m, new[: most - 6])
    assert ok.shape[2] == most and ok.kind == "template" and pipeline.old_rows_unchanged(m, ok)
