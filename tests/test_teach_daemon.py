"""Teach on a live daemon: map/teach start/stop builds and loads a map, no bin is lost."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    KEY,
    Collector,
    connect_when_up,
    free_port,
    map_events,
    places,
    start_daemon,
    start_teaching_daemon,
    stop,
    teach,
    teach_extra,
)

from lensd.bus import protocol
from lensd.cli import main as cli
from lensd.io import mapfile, synth
from lensd.io.eventfiles import write_events_npz


@pytest.fixture(scope="module")
def route(teach_route):
    """The 12 s synthetic route (conftest): a.lensmap and query events, as start_daemon wants."""
    d, map_id, _ = teach_route
    return d, map_id, None


def wall_positions(now: float, step: float = 0.5) -> str:
    """Unix-time positions from a minute before ``now`` to a minute after, 10 m per wall
    second: at the daemon's 10x sim speed, 1 m per device second (on a host that keeps up)."""
    t = now + np.arange(-60.0, 60.0, step)
    return "t,x,y\n" + "".join(f"{ti:.6f},{10 * (ti - now):.3f},0\n" for ti in t)


def test_teach_round_on_a_live_daemon(route, tmp_path):
    d, map_a, _ = route
    p, port, maps = start_teaching_daemon(d, tmp_path)
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 2)
            assert teach(bus, "status")["state"] == "idle"
            assert "no teach is recording" in teach(bus, "stop")
            # too short: fails with the reason, the serving map stays (one place an hour: too
            # short however long a slow host takes between the start and the stop)
            assert teach(bus, "start", place_every="3600")["state"] == "recording"
            assert "already recording" in teach(bus, "start")
            assert teach(bus, "stop")["state"] == "building"
            assert c.wait(lambda g: any(m["event"] == "teach_failed" for m in map_events(g))), \
                (teach(bus, "status")["state"], [m["event"] for m in map_events(c.got)])
            failed = [m for m in map_events(c.got) if m["event"] == "teach_failed"][0]
            assert "too short" in failed["reason"] and failed["teach"]["state"] == "failed"
            assert bus.get("lensd/r1/status", timeout=3)[0].decode()["map"]["map_id"] == map_a
            # a real drive: 12 s of device time, built in the background, loaded
            started = teach(bus, "start", name="route-b")
            assert started["state"] == "recording" and started["extend"] is False
            n0 = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n0 + 12)
            # positions on the wall clock (unix s): converted with the recording's anchor; ones
            # logged an hour before are refused saying the spans, and the recording goes on
            old = wall_positions(time.time() - 3600)
            said = teach(bus, "stop", payload=old.encode(), positions_clock="wall")
            assert isinstance(said, str) and "do not overlap the recording" in said and "converted from wall time" in said
            assert teach(bus, "status")["state"] == "recording"
            # issue 19: a positions CSV of many MB (under the payload limit) goes through within the
            # --timeout given: it was "refused: Timeout" after 5 s, then carried out anyway
            csv = tmp_path / "wall.csv"
            csv.write_text(wall_positions(time.time(), step=0.0002))
            assert csv.stat().st_size > 12_000_000
            # ... and one the daemon cannot do in the asker's time is refused and not done later
            assert cli.main(["teach", "stop", "r1", "--connect", f"tcp/127.0.0.1:{port}", "--positions", str(csv),
                             "--timeout", "0.5"]) != 0
            time.sleep(3)  # past the daemon's parse of it
            assert teach(bus, "status")["state"] == "recording"
            assert cli.main(["teach", "stop", "r1", "--connect", f"tcp/127.0.0.1:{port}", "--positions", str(csv),
                             "--json", "--timeout", "40"]) == 0  # --positions-clock auto: unix times are wall
            stopped = teach(bus, "status")
            assert stopped["state"] in ("building", "done") and stopped["events"] > 0
            assert c.wait(lambda g: any(m["event"] == "teach_built" for m in map_events(g)), timeout=60)
            built = [m for m in map_events(c.got) if m["event"] == "teach_built"][0]
            new_id = built["map_id"]
            assert new_id and new_id != map_a
            assert c.wait(lambda g: len([m for m in places(g) if m["map_id"] == new_id]) >= 3)
            status = teach(bus, "status")
            assert status["state"] == "done" and status["loaded"] is True and status["map_id"] == new_id
            assert any(m["event"] == "teach_progress" for m in map_events(c.got))
            loaded = [m for m in map_events(c.got) if m["event"] == "loaded"]
            assert loaded and loaded[-1]["map_id"] == new_id
            # a teach that extends the serving map
            assert teach(bus, "start", extend="1", name="route-b2")["extend"] is True
            n1 = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n1 + 6)
            teach(bus, "stop")
            assert c.wait(lambda g: len([m for m in map_events(g) if m["event"] == "teach_built"]) >= 2, timeout=60)
            ext_id = [m for m in map_events(c.got) if m["event"] == "teach_built"][-1]["map_id"]
            assert c.wait(lambda g: any(m["map_id"] == ext_id for m in places(g)))
            got = list(c.got)
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out
    pl = places(got)
    seqs = [m["seq"] for m in pl]
    assert np.all(np.diff(seqs) == 1), "a place message was lost while teaching"
    assert np.all(np.diff([m["bin"] for m in pl]) == 1), "a bin was lost while teaching"
    m = mapfile.load(maps / "route-b.lensmap")
    assert m.map_id == new_id and m.shape[2] >= 11
    rec = tmp_path / "teach" / m.training["recordings"][0]["name"]
    # the anchor is kept beside, at the rate the device's clock kept: --speed 10 on a host that
    # keeps up, less on one that does not (the software Speck's clock follows its replay)
    rate = json.loads(Path(str(rec) + ".json").read_text())["device_rate"]
    assert 0.0 < rate <= 10.0 * 1.01
    # places every device second, the positions 10 m per wall second: 10 / rate m apart
    x = np.array([p.position[0] for p in m.places])
    assert np.median(np.diff(x)) == pytest.approx(10.0 / rate, rel=0.05)
    e = mapfile.load(maps / "route-b2.lensmap")
    n = m.shape[2]
    assert e.map_id == ext_id and e.shape[2] >= n + 5
    assert np.array_equal(e.chip.w_out[:n], m.chip.w_out) and np.array_equal(e.chip.w_feat, m.chip.w_feat)
    assert len(e.training["recordings"]) == 2  # recalibrated on both recordings, still on disk
    assert sorted(x.name for x in maps.iterdir()) == ["route-b.lensmap", "route-b2.lensmap"]  # no temporary left
    assert list((tmp_path / "teach").glob("*.npy"))  # the recording is kept beside


def test_teach_is_off_unless_allowed(route, tmp_path):
    d, _, _ = route
    p, port, _ = start_daemon(d, tmp_path, robot="r1")
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 1)
            assert bus.get(KEY, params={"action": "status"}, timeout=2) == []
            assert bus.get("lensd/r1/status", timeout=5)[0].decode()["features"]["teach"] is False
            # issue 19: the CLI tells "teach is off" from "daemon down" (both exit 69)
            r = subprocess.run([sys.executable, "-m", "lensd", "teach", "start", "r1", "--connect",
                                f"tcp/127.0.0.1:{port}", "--timeout", "2"], capture_output=True, text=True, timeout=60)
            assert r.returncode == 69 and "teach is off on r1" in r.stderr, (r.returncode, r.stderr)
            r = subprocess.run([sys.executable, "-m", "lensd", "status", "r1", "--connect", f"tcp/127.0.0.1:{port}"],
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 0 and "teach off" in r.stdout and "remote map loading off" in r.stdout, r.stdout
    finally:
        stop(p)


@pytest.fixture(scope="module")
def template_route(tmp_path_factory, teach_route):
    """The 12 s route with a template map serving (a.lensmap), calibrated on its events."""
    from lensd.core.frontend import FrontEnd
    from lensd.io.mapfile import Place, Preprocessing
    from lensd.maps import pipeline

    d = tmp_path_factory.mktemp("teachtemplate")
    pair = teach_route[2]
    pre = Preprocessing(sensor_size=tuple(pair.config.sensor_size))
    front = FrontEnd.from_preprocessing(pre)
    counts = synth.input_frames(pair.reference, pair.config, front).reshape(pair.reference.n_places, -1).astype(float)
    m = pipeline.make_map(counts, preprocessing=pre, places=[Place(i) for i in range(len(counts))],
                          sequence_length=3, model="template")
    t, idx = front(pair.reference.events)
    pipeline.calibrate_events(m, t - (int(pair.reference.events["t"][0]) // 1_000_000) * 1_000_000, idx, len(counts))
    mapfile.save(m, d / "a.lensmap")
    write_events_npz(d / "query.npz", pair.query.events)
    return d, m


def test_a_teach_that_extends_a_template_map_keeps_its_kind(template_route, tmp_path):
    from lensd.maps import pipeline

    d, served = template_route
    p, port, maps = start_teaching_daemon(d, tmp_path)  # teach_dir in tmp_path, never the host's /var/lib/lensd
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 1)
            # issue 19: the teacher is a real output (no "'Teacher' object has no attribute 'on_bus'"),
            # and the status says teach is on
            st = bus.get("lensd/r1/status", timeout=5)[0].decode(protocol.SCHEMA_STATUS)
            assert st["counters"]["errors"] == 0 and st["last_error"] is None, st
            assert st["features"] == {"teach": True, "remote_load": False}
            # issue 19: a spacing that cannot make a map is refused at start, not after the drive
            for bad in ("1e-9", "1e308"):
                said = teach(bus, "start", place_every=bad)
                assert isinstance(said, str) and "place spacing must be" in said, said
            assert teach(bus, "status")["state"] == "idle"
            assert "place spacing" in teach(bus, "start", place_every_m="0.0000001")
            assert teach(bus, "start")["state"] == "recording"
            assert teach(bus, "cancel")["state"] == "idle"  # and says so in the log (below)
            assert teach(bus, "start", extend="1", name="grown")["extend"] is True
            n0 = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n0 + 6)
            teach(bus, "stop")
            def ended(g):
                return [m for m in map_events(g) if m["event"] in ("teach_built", "teach_failed") and m["reason"] != "cancelled"]

            assert c.wait(ended, timeout=60)
            done = ended(c.got)[0]
            assert done["event"] == "teach_built", done.get("reason")
            assert c.wait(lambda g: any(m["map_id"] == done["map_id"] for m in places(g)))
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out
    assert "teach cancelled" in out, out[-3000:]
    e = mapfile.load(maps / "grown.lensmap")
    assert e.map_id == done["map_id"] and e.kind == "template" and e.shape[2] >= served.shape[2] + 5
    assert pipeline.old_rows_unchanged(served, e)
    assert len(e.calibration["place_activity"]) == e.shape[2]


def test_a_build_cut_short_by_a_stop_is_said_and_resumed_at_the_next_start(route, tmp_path):
    """issue 19: Ctrl-C, systemctl stop or a restart during a teach build dropped it silently."""
    d, map_a, _ = route
    extra = teach_extra(tmp_path)
    p, port, maps = start_daemon(d, tmp_path, extra=extra)
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 1)
            assert teach(bus, "start", name="cut")["state"] == "recording"
            n0 = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n0 + 40)  # 40 device seconds: a build of some seconds
            assert teach(bus, "stop")["state"] == "building"
            rc, _, out = stop(p)  # at once: the build is under way
            events = [m for m in map_events(c.got) if m["event"] == "teach_failed"]
    finally:
        if p.poll() is None:
            stop(p)
    assert rc == 0, out
    assert "teach build interrupted" in out, out[-3000:]
    assert any("build interrupted" in (m["reason"] or "") and "resumed at the next start" in m["reason"] for m in events)
    assert not (maps / "cut.lensmap").exists() and list((tmp_path / "teach").glob("*.npy.build.json"))
    p, port, _ = start_daemon(d, tmp_path, port=free_port(), extra=extra)
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: any(m["event"] == "teach_built" for m in map_events(g)), timeout=90)
    finally:
        rc, _, out = stop(p)
    assert rc == 0 and "teach build resumed" in out, out[-3000:]
    assert (maps / "cut.lensmap").exists() and not list((tmp_path / "teach").glob("*.npy.build.json"))
