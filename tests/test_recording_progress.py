"""Long recordings show their progress and stop cleanly at a free-space floor
(lensd/io/recording.py RecordingMonitor; lensd record; the daemon's teach)."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from lensd.cli import main as cli
from lensd.cli.watch import render_status, teach_text
from lensd.core.events import EVENT_DTYPE
from lensd.io.eventfiles import write_events_npz
from lensd.io.recording import HEADER_BYTES, EventRecorder, RecordingMonitor


def chunk(t0_us, n):
    ev = np.zeros(n, dtype=EVENT_DTYPE)
    ev["t"] = t0_us + np.arange(n)
    return ev


def test_rates_free_space_and_minutes_left(tmp_path):
    now = [100.0]
    free = [10_000_000_000]
    rec = EventRecorder(tmp_path / "r.npy")
    mon = RecordingMonitor(rec, 1_000_000_000, every_s=1.0, clock=lambda: now[0],
                           disk_usage=lambda p: SimpleNamespace(free=free[0]))
    first = mon.check()
    assert first.events == 0 and first.bytes == HEADER_BYTES and first.minutes_left is None and first.stop is None
    assert mon.check() is None  # throttled
    t = 0
    for _ in range(4):  # 1 s apart, 100 k events (1.3 MB) each
        rec.append(chunk(t, 100_000))
        t += 100_000
        now[0] += 1.0
        free[0] -= 1_300_000
        snap = mon.check()
    assert snap.events == 400_000 and snap.bytes == HEADER_BYTES + 400_000 * EVENT_DTYPE.itemsize
    assert snap.events_per_s == pytest.approx(100_000) and snap.bytes_per_s == pytest.approx(1_300_000)
    assert snap.minutes_left == pytest.approx((free[0] - 1e9) / 1.3e6 / 60)
    assert "100.0 kev/s" in snap.text() and "MB written" in snap.text() and "min left" in snap.text()
    # the floor: the reason, and a file that stays valid
    free[0] = 999_999_999
    now[0] += 1.0
    stop = mon.check()
    assert stop.stop and "below the floor of 1.0 GB" in stop.stop and stop.minutes_left == 0.0
    rec.close()
    assert len(np.load(tmp_path / "r.npy")) == 400_000


def test_lensd_record_ends_cleanly_at_the_floor(tmp_path, capsys):
    ev = np.sort(np.random.default_rng(1).integers(0, 5_000_000, 50_000))
    src = np.zeros(len(ev), dtype=EVENT_DTYPE)
    src["t"] = ev
    write_events_npz(tmp_path / "src.npz", src)
    out = tmp_path / "rec.npy"
    base = ["record", "--device", "sim", "--source", "events", "--source-path", str(tmp_path / "src.npz"),
            "--speed", "20", "--out", str(out)]
    assert cli.main(base + ["--min-free-mb", "1e15"]) == 0  # no disk has that much: ends at the first check
    cap = capsys.readouterr()
    assert "below the floor" in cap.err and "MB)" in cap.out
    meta = json.loads((tmp_path / "rec.npy.json").read_text())
    assert "below the floor" in meta["stopped"]
    rec = np.load(out)  # valid, and what it holds is the source's start
    assert len(rec) == meta["events"] < len(src) and np.array_equal(rec, src[: len(rec)])
    # with the default floor it runs to the end
    assert cli.main(base) == 0
    assert "stopped" not in json.loads((tmp_path / "rec.npy.json").read_text())
    assert len(np.load(out)) == len(src)


def test_status_shows_a_teach_recordings_bytes():
    t = {"state": "recording", "extend": False, "seconds": 12.0, "events": 5000, "bytes": 65_256,
         "free_bytes": 12_000_000_000, "minutes_left": 152.4}
    assert teach_text(t) == "recording, 12 s, 5000 events, 0.1 MB written, 12000.0 MB free, ~152 min left"
    msg = {"robot_id": "r1", "state": "running", "teach": t}
    assert any(line.startswith("teach      recording, 12 s") for line in render_status(msg))


def test_daemon_teach_stops_at_the_floor_with_the_reason_on_the_bus(tmp_path):
    from helpers import Collector, connect_when_up, map_events, places, start_teaching_daemon, stop, teach

    from lensd.io import mapfile, synth
    from lensd.maps.demo import train_route_map

    d = tmp_path / "route"
    d.mkdir()
    pair = synth.generate_route(synth.RouteConfig(seed=4, duration_s=8.0))
    mapfile.save(train_route_map(pair, sequence_length=3), d / "a.lensmap")
    write_events_npz(d / "query.npz", pair.query.events)
    p, port, _maps = start_teaching_daemon(d, tmp_path, "[recording]\nmin_free_mb = 1e15\nprogress_period_s = 0.2\n")
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 1)
            assert teach(bus, "start")["state"] == "recording"
            assert c.wait(lambda g: any(m["event"] == "teach_progress" and "below the floor" in (m["reason"] or "")
                                        for m in map_events(g)))
            ev = [m for m in map_events(c.got) if m["event"] == "teach_progress"][0]
            assert "below the floor" in ev["teach"]["stopped"] and ev["teach"]["bytes"] >= 256
            st = bus.get("lensd/r1/status", timeout=3)[0].decode()
            assert "teach" in st and st["teach"]["state"] in ("building", "failed", "done")
    finally:
        stop(p)
