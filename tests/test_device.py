"""The device layer: the software Speck device, its event sources, pacing and power."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import events_for, sensor_map

from lensd.core.chip import SoftSpeck, count_spikes
from lensd.devices.sim import (
    ArraySource,
    DeviceError,
    PowerModel,
    PowerTrace,
    SimDevice,
    rate_coded_events,
    source_from_events,
)
from lensd.maps import pipeline

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_sim_device_paces_in_device_time_and_matches_the_soft_speck():
    m, counts = sensor_map()
    ev = events_for(counts, m.preprocessing)
    clock = FakeClock()
    dev = SimDevice(source_from_events(ev, loop=False), speed=2.0, clock=clock)
    dev.load_map(m)
    spikes, wm = dev.read(0.0)
    assert wm == 0 and len(spikes) == 0  # no wall time has passed: no device time either
    clock.t += 1.0  # one wall second at 2x = two device seconds
    got, wm = [], 0
    spikes, wm = dev.read(0.0)
    assert wm == 2_000_000
    assert len(spikes) == 0 or spikes["t"].max() < wm
    got.append(spikes)
    clock.t += 10.0
    while not dev.finished:
        s, wm = dev.read(0.0)
        got.append(s)
    allsp = np.concatenate(got)
    # the same events through a bare SoftSpeck give the same counts per bin
    ref = SoftSpeck(m.chip)
    from lensd.core.frontend import FrontEnd

    t, idx = FrontEnd.from_preprocessing(m.preprocessing)(ev)
    want = count_spikes(ref.feed(t, idx), m.shape[2], 0, 1_000_000, len(counts))
    have = count_spikes(allsp, m.shape[2], 0, 1_000_000, len(counts))
    assert have.sum() > 0
    np.testing.assert_array_equal(have, want)
    assert dev.stats()["input_events"] == len(t)


def test_sim_device_localises_its_own_reference():
    m, counts = sensor_map(places=8)
    ev = events_for(counts, m.preprocessing, seed=1)
    clock = FakeClock()
    dev = SimDevice(source_from_events(ev, loop=False), speed=1.0, clock=clock)
    dev.load_map(m)
    clock.t += 100.0
    sp = []
    while not dev.finished:
        sp.append(dev.read(0.0)[0])
    c = count_spikes(np.concatenate(sp), m.shape[2], 0, 1_000_000, len(counts))
    best = pipeline.scores(m, c.astype(float)).argmax(axis=1)
    assert (best == np.arange(len(counts))).mean() >= 0.75


def test_looped_source_repeats_with_shifted_times():
    t = np.array([0, 500_000, 999_999], np.int64)
    src = ArraySource(t=t, idx=np.array([0, 1, 2]), duration_us=1_000_000, loop=True)
    tt, ii, _ = src.window(0, 3_000_000)
    assert list(tt) == [0, 500_000, 999_999, 1_000_000, 1_500_000, 1_999_999, 2_000_000, 2_500_000, 2_999_999]
    assert list(ii) == [0, 1, 2] * 3
    once = ArraySource(t=t, idx=np.array([0, 1, 2]), duration_us=1_000_000, loop=False)
    assert len(once.window(0, 3_000_000)[0]) == 3


def test_load_map_refuses_a_map_that_does_not_fit_or_does_not_match():
    m, counts = sensor_map()
    dev = SimDevice(ArraySource(t=np.zeros(0, np.int64), idx=np.zeros(0, int), duration_us=1, n_inputs=49), clock=FakeClock())
    with pytest.raises(DeviceError, match="49 inputs"):
        dev.load_map(m)  # a 7x7 frame source and a 100-input map
    with pytest.raises(DeviceError, match="no map loaded"):
        SimDevice(source_from_events(events_for(counts, m.preprocessing)), clock=FakeClock()).read(0.0)


def test_rate_code_spikes_with_the_pixel_probability():
    f = np.array([[0.0, 0.25, 1.0]] * 4)
    t, idx = rate_coded_events(f, steps=1000, seed=3)
    per = np.bincount(idx, minlength=3) / 4
    assert per[0] == 0 and per[2] == 1000
    assert abs(per[1] - 250) < 40
    assert np.all(np.diff(t) >= 0) and t.max() < 4_000_000


def test_power_model_says_it_is_a_model_and_moves_with_activity():
    """issue 19: the model was flat in activity; the real trace moves between 1.0 and 5.5 mW."""
    from lensd.devices.sim import REFERENCE_EVENTS_PER_S

    m = PowerModel()
    idle, typical, busy = m.reading(0.0), m.reading(REFERENCE_EVENTS_PER_S), m.reading(1e9)
    assert idle.source == "model" and set(idle.tracks) == {"io", "ram", "logic", "vddd", "vdda"}
    assert abs(idle.total_w - 1.056e-3) < 2e-5 and abs(busy.total_w - 5.487e-3) < 2e-5  # the trace's range
    assert abs(typical.total_w - 2.664e-3) < 2e-5
    assert idle.total_w < m.reading(REFERENCE_EVENTS_PER_S / 2).total_w < typical.total_w < busy.total_w
    # the real trace's per-channel means at the typical rate (the model's constants are in code)
    for name, mw in {"io": 0.059, "ram": 0.609, "logic": 1.281, "vddd": 0.086, "vdda": 0.639}.items():
        assert abs(typical.tracks[name] * 1e3 - mw) <= 0.01 * mw + 0.002, (name, typical.tracks[name])
    assert busy.tracks["logic"] > 4 * idle.tracks["logic"] and abs(busy.tracks["vdda"] - idle.tracks["vdda"]) < 5e-5
    assert all(v >= 0 for v in idle.tracks.values())


@pytest.mark.skipif(not (SHARED / "speck-power").is_dir(), reason="../shared/data/speck-power not present")
def test_power_model_constants_are_the_fit_of_the_real_trace():
    from lensd.devices.sim import POWER_FIT, fit_power_trace

    fit = fit_power_trace(np.load(SHARED / "speck-power" / "speck2f_lens_localization_power.npy"))
    for key in ("idle_w", "mean_w", "max_w"):
        assert fit[key] == pytest.approx(POWER_FIT[key], rel=1e-3), key
    for name, (a, b) in fit["lines"].items():
        assert POWER_FIT["lines"][name] == pytest.approx((a, b), rel=1e-3, abs=1e-8), name
        assert POWER_FIT["track_means_w"][name] == pytest.approx(fit["track_means_w"][name], rel=1e-3)


@pytest.mark.skipif(not (SHARED / "speck-power").is_dir(), reason="../shared/data/speck-power not present")
def test_power_trace_replays_the_recorded_speck2f_trace():
    tr = PowerTrace(SHARED / "speck-power" / "speck2f_lens_localization_power.npy")
    rs = [tr.reading(1.0) for _ in range(122)]
    assert all(r.source.startswith("replay:speck2f") for r in rs)
    mean_mw = np.mean([r.total_w for r in rs]) * 1000
    assert 2.5 < mean_mw < 2.9  # the recording's ~2.67 mW


def test_power_trace_rejects_a_wrong_shape(tmp_path):
    p = tmp_path / "bad.npy"
    np.save(p, np.zeros((3, 10, 2)))
    with pytest.raises(DeviceError, match="5 tracks"):
        PowerTrace(p)


# --- streamed sources ------------------------------------------------------------------------


def _windows(src, t_end, step):
    out = [src.window(t, min(t + step, t_end)) for t in range(0, t_end, step)]
    return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])


@pytest.mark.parametrize("loop", [True, False])
def test_a_streamed_file_source_gives_what_the_in_memory_one_gives(tmp_path, loop):
    from lensd.devices.sim import StreamSource, source_from_file
    from lensd.io.eventfiles import open_events

    m, counts = sensor_map(places=3)
    ev = events_for(counts, m.preprocessing, seed=2)
    ev["t"] += 2_345_678  # a recording that does not start at 0
    np.save(tmp_path / "rec.npy", ev)
    mem = source_from_events(ev, loop=loop)
    streamed = StreamSource(open_events(tmp_path / "rec.npy", chunk_events=97), loop=loop)
    assert streamed.duration_us == mem.duration_us and streamed.extent == mem.extent
    for step in (20_000, 100_000, 730_000):  # laps and chunk edges fall anywhere in a window
        a, b = _windows(mem, 3 * mem.duration_us, step), _windows(streamed, 3 * mem.duration_us, step)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    src = source_from_file(tmp_path / "rec.npy", loop=loop)
    assert isinstance(src, StreamSource)
    # and the device runs on it as on the in-memory source
    outs = []
    for s in (src, source_from_events(ev, loop=loop)):
        clock = FakeClock()
        dev = SimDevice(s, speed=1.0, clock=clock)
        dev.load_map(m)
        clock.t += 5.0
        outs.append(np.concatenate([dev.read(0.0)[0] for _ in range(3)]))
    np.testing.assert_array_equal(outs[0], outs[1])
    assert len(outs[0]) > 0


def test_a_source_far_out_of_order_is_sorted_in_memory_when_small(tmp_path):
    from lensd.devices.sim import ArraySource, source_from_file

    m, counts = sensor_map(places=3)
    ev = events_for(counts, m.preprocessing)
    np.save(tmp_path / "rev.npy", ev[::-1].copy())
    src = source_from_file(tmp_path / "rev.npy", description="rev", chunk_events=100)
    assert isinstance(src, ArraySource) and "sorted in memory" in src.description
    assert np.array_equal(src.t, np.sort(ev["t"]))


def test_a_map_whose_sensor_is_smaller_than_the_source_is_refused():
    m, counts = sensor_map()
    ev = events_for(counts, m.preprocessing)
    ev["x"][0] = 300  # the source reaches beyond the map's 128x128 sensor
    dev = SimDevice(source_from_events(ev), clock=FakeClock())
    with pytest.raises(DeviceError, match=r"map sensor 128x128 is smaller than the source's events \(they reach 301x"):
        dev.load_map(m)


def test_frame_source_draws_each_bin_the_same_whatever_the_windows():
    from lensd.devices.sim import FrameSource

    f = np.random.default_rng(0).random((5, 9))
    a = _windows(FrameSource(f, seed=4), 5_000_000, 1_000_000)
    b = _windows(FrameSource(f, seed=4), 5_000_000, 60_000)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    per = np.bincount(a[1], minlength=9) / 5
    assert np.all(np.abs(per - 1000 * f.mean(axis=0)) < 120)  # the rate code: p(spike) = intensity


def test_the_demo_cache_is_a_streamable_npy_named_by_map_kind(tmp_path):
    from lensd.core import models
    from lensd.io import mapfile
    from lensd.io.eventfiles import read_events, write_events_npy
    from lensd.maps import demo

    m, counts = sensor_map(places=3)
    ev = events_for(counts, m.preprocessing)
    d = demo.asset_dir(directory=tmp_path)
    assert d.name == f"demo-v5-{models.DEFAULT_KIND}-0-90s"  # a cache of another kind has another name
    d.mkdir()
    mapfile.save(m, d / "demo.lensmap")
    write_events_npy(d / "query_events.npy", ev)
    assert demo.is_cached(directory=tmp_path)
    mp, qp = demo.demo_assets(directory=tmp_path)
    assert (mp, qp) == (d / "demo.lensmap", d / "query_events.npy")  # used as is, not rebuilt
    assert np.array_equal(read_events(qp), ev)
    assert np.array_equal(np.load(qp, mmap_mode="r"), ev)  # plain .npy: memory-mapped, streamed


def test_a_device_that_fell_behind_catches_up_in_bounded_reads():
    m, counts = sensor_map()
    ev = events_for(counts, m.preprocessing)
    clock = FakeClock()
    dev = SimDevice(source_from_events(ev, loop=True), speed=1.0, clock=clock, max_read_us=500_000)
    dev.load_map(m)
    clock.t += 60.0  # a minute of device time is due at once
    marks = [dev.read(0.0)[1] for _ in range(4)]
    assert marks == [500_000, 1_000_000, 1_500_000, 2_000_000]  # never more than max_read_us per call
    # its clock is held at one bin (the map's, 1 s) past what it has replayed, not the minute
    # due: wall instants paired with it (positions, the teach's anchor) land where the events are
    assert m.preprocessing.bin_us == 1_000_000
    assert dev.now_us() == 2_000_000 + 1_000_000
    for _ in range(200):
        dev.read(0.0)
    assert dev.now_us() == 60_000_000  # caught up: speed x wall time again
    clock.t += 0.5
    assert dev.now_us() == 60_500_000  # a backlog under a bin: delivery latency, the clock runs on
    clock.t += 1.0
    assert dev.now_us() == 61_000_000  # until the next read
    dev.read(0.0)
    assert dev.now_us() == 60_500_000 + 1_000_000  # one bounded read (max_read_us) later


def test_the_configured_event_file_is_streamed_by_the_opened_device(tmp_path):
    from lensd.config import load_config
    from lensd.devices.sim import StreamSource

    m, counts = sensor_map(places=3)
    ev = events_for(counts, m.preprocessing)
    np.savez_compressed(tmp_path / "rec.npz", events=ev)
    cfg = load_config(None, {"device.sim.source": "events", "device.sim.path": str(tmp_path / "rec.npz")})
    dev = SimDevice.open(cfg)
    assert isinstance(dev.source, StreamSource) and dev.source.n_events == len(ev)
    assert dev.max_read_us is not None  # the daemon's device catches up in bounded reads
    dev.load_map(m)
    dev.close()


def test_a_recording_that_breaks_under_a_streamed_source_is_a_lost_device(tmp_path):
    from lensd.devices.base import DeviceLostError
    from lensd.devices.sim import source_from_file

    m, counts = sensor_map(places=3)
    ev = events_for(counts, m.preprocessing)
    np.save(tmp_path / "rec.npy", ev)
    clock = FakeClock()
    dev = SimDevice(source_from_file(tmp_path / "rec.npy"), clock=clock)
    dev.load_map(m)
    bad = ev.astype([("t", "<i8"), ("x", "<i4"), ("y", "<u2"), ("p", "u1")])
    bad["x"] = -1
    np.save(tmp_path / "rec.npy", bad)  # overwritten while replayed: the next lap reads it
    clock.t += 10.0
    with pytest.raises(DeviceLostError, match="event source failed: .*negative x"):
        for _ in range(10):
            dev.read(0.0)
