"""Teach on a live daemon: map/teach start/stop builds and loads a map, no bin is lost."""
from __future__ import annotations

import numpy as np
import pytest

from lensd import mapfile, protocol, synth
from lensd.demo import train_route_map
from lensd.events import write_events_npz
from tests.test_daemon import Collector, connect_when_up, places, start_daemon, stop


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    """A 12 s synthetic route: a map of it (as start_daemon wants: a.lensmap) and query events."""
    d = tmp_path_factory.mktemp("teachroute")
    pair = synth.generate_route(synth.RouteConfig(seed=4, duration_s=12.0))
    m = train_route_map(pair, sequence_length=3)
    mapfile.save(m, d / "a.lensmap")
    write_events_npz(d / "query.npz", pair.query.events)
    return d, m.map_id, None

KEY = "lensd/r1/" + protocol.KEY_MAP_TEACH


def teach(bus, action, payload=None, **params):
    replies = bus.get(KEY, params={"action": action, **params}, payload=payload, timeout=10)
    assert replies, f"no reply to teach {action}"
    r = replies[0]
    return r.decode(protocol.SCHEMA_TEACH) if r.ok else r.error_reason()


def map_events(got):
    return [m for k, m in got if k.endswith("/map/event")]


def test_teach_round_on_a_live_daemon(route, tmp_path):
    d, map_a, _ = route
    cfg = tmp_path / "teach.toml"
    cfg.write_text(f'[map]\nteach_dir = "{tmp_path / "teach"}"\n')
    p, port, maps = start_daemon(d, tmp_path, extra=("--allow-teach", "--config", str(cfg)))
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 2)
            assert teach(bus, "status")["state"] == "idle"
            assert "no teach is recording" in teach(bus, "stop")
            # too short: fails with the reason, the serving map stays
            assert teach(bus, "start")["state"] == "recording"
            assert "already recording" in teach(bus, "start")
            teach(bus, "stop")
            assert c.wait(lambda g: any(m["event"] == "teach_failed" for m in map_events(g)))
            failed = [m for m in map_events(c.got) if m["event"] == "teach_failed"][0]
            assert "too short" in failed["reason"] and failed["teach"]["state"] == "failed"
            assert bus.get("lensd/r1/status", timeout=3)[0].decode()["map"]["map_id"] == map_a
            # a real drive: 12 s of device time, built in the background, loaded
            started = teach(bus, "start", name="route-b")
            assert started["state"] == "recording" and started["extend"] is False
            n0 = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n0 + 12)
            stopped = teach(bus, "stop")
            assert stopped["state"] == "building" and stopped["events"] > 0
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
    finally:
        stop(p)
