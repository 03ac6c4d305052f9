"""The daemon in process against what a user or a peer can throw at it: maps it must refuse
before the swap, a map that fails in use, odd files in the map directory, a flood of maps,
an oversize remote payload. Nothing may stop the loop, nothing may be dropped silently."""
from __future__ import annotations

import dataclasses
import os
import shutil
import time

import numpy as np
import pytest
from helpers import live, places

from lensd.bus import protocol
from lensd.config import load_config
from lensd.devices.sim import SimDevice, source_from_events
from lensd.io import mapfile, synth
from lensd.io.eventfiles import read_events, write_events_npz
from lensd.maps.demo import train_route_map


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    d = tmp_path_factory.mktemp("hroute")
    pair = synth.generate_route(synth.RouteConfig(seed=4, duration_s=15.0))
    m = train_route_map(pair, sequence_length=3)
    mapfile.save(m, d / "a.lensmap")
    mapfile.save(train_route_map(pair, seed=1, sequence_length=3), d / "b.lensmap")
    write_events_npz(d / "query.npz", pair.query.events)
    return d, m


def events(got, kind=None):
    return [m for k, m in got if k.endswith("/map/event") and (kind is None or m["event"] == kind)]


def gap_free(got) -> bool:
    seq = [m["seq"] for m in places(got)]
    bins = [m["bin"] for m in places(got)]
    return bool(seq) and np.all(np.diff(seq) == 1) and np.all(np.diff(bins) == 1)


def test_the_daemon_is_on_the_bus_starting_before_it_runs(route, tmp_path):
    with live(route, tmp_path) as (dmn, bus, c, maps):
        assert c.wait(lambda g: len(places(g)) >= 2)
    states = [m["state"] for k, m in c.got if k.endswith("/status")]
    assert states[0] == "starting" and "running" in states
    first = next(m for k, m in c.got if k.endswith("/status"))
    assert first["map"] is None and first["device"]["backend"] == "none"


def test_odd_files_in_the_map_dir_are_rejected_and_a_flood_is_all_loaded(route, tmp_path):
    d, m = route
    with live(route, tmp_path) as (dmn, bus, c, maps):
        assert c.wait(lambda g: len(places(g)) >= 2)
        os.mkfifo(maps / "fifo.lensmap")
        os.symlink("/dev/zero", maps / "zero.lensmap")
        os.symlink(maps / "nowhere", maps / "dangling.lensmap")
        for i in range(6):  # more than any queue the daemon holds
            shutil.copy(d / "b.lensmap", maps / f".tmp{i}")
            os.rename(maps / f".tmp{i}", maps / f"m{i}.lensmap")
        assert c.wait(lambda g: len(events(g, "loaded")) >= 7 and len(events(g, "rejected")) >= 3, timeout=30)
        n = len(places(c.got))
        assert c.wait(lambda g: len(places(g)) >= n + 3)  # still localising
    rejected = {os.path.basename(e["origin"]): e["reason"] for e in events(c.got, "rejected")}
    assert "not a regular file" in rejected["fifo.lensmap"]
    assert "not a regular file" in rejected["zero.lensmap"]
    assert "cannot open" in rejected["dangling.lensmap"]
    loaded = {os.path.basename(e["origin"]) for e in events(c.got, "loaded")}
    assert {f"m{i}.lensmap" for i in range(6)} <= loaded
    assert gap_free(c.got)


def test_a_map_for_another_sensor_is_rejected_before_the_swap(route, tmp_path, small_map):
    small = tmp_path / "small.lensmap"
    mapfile.save(small_map, small)  # a 3x3 sensor; the source's events span 128x128
    with live(route, tmp_path) as (dmn, bus, c, maps):
        assert c.wait(lambda g: len(places(g)) >= 2)
        os.rename(small, maps / "small.lensmap")
        assert c.wait(lambda g: events(g, "rejected"), timeout=20)
        n = len(places(c.got))
        assert c.wait(lambda g: len(places(g)) >= n + 3)
    reason = events(c.got, "rejected")[0]["reason"]
    assert "smaller than the source's events" in reason
    assert {m["map_id"] for m in places(c.got)} == {route[1].map_id}
    assert gap_free(c.got)


@pytest.mark.parametrize("behind", [False, True], ids=["keeping-up", "behind"])
def test_a_map_that_fails_in_use_is_rolled_back(route, tmp_path, behind):
    """``behind``: the device reads 2 bins at a time, as one that fell behind does (a slow
    CPU: seen on aarch64 under emulation). The bin after the swap that the device had
    already run on the old map must not count as the new map working."""
    d, m = route
    bad_id = mapfile.load(d / "b.lensmap").map_id

    class Garbling(SimDevice):
        """Hands out spike records the localiser cannot read while map b is on it (a
        backend fault that only shows once a map is in use)."""

        def load_map(self, mp):
            super().load_map(mp)
            self.garble = mp.map_id == bad_id

        def read(self, timeout_s):
            if behind:  # more than 2 bins (0.1 s each at speed 10) are due; max_read_us caps it at 2
                time.sleep(0.25)
            sp, wm = super().read(timeout_s)
            if getattr(self, "garble", False) and len(sp):
                sp = np.zeros(len(sp), dtype=[("t", "<i8"), ("neuron", "<u2")])
            return sp, wm

    ev = read_events(d / "query.npz")
    with live(route, tmp_path, factory=lambda cfg: Garbling(source_from_events(ev, loop=True), speed=10.0)) as (
            dmn, bus, c, maps):
        assert c.wait(lambda g: len(places(g)) >= 2)
        shutil.copy(d / "b.lensmap", maps / ".t")
        os.rename(maps / ".t", maps / "b.lensmap")
        assert c.wait(lambda g: any("rolled back" in (e["reason"] or "") for e in events(g, "rejected")), timeout=20)
        n = len(places(c.got))
        assert c.wait(lambda g: len(places(g)) >= n + 3)
    after = places(c.got)[-3:]
    assert {p["map_id"] for p in after} == {m.map_id}
    assert dmn.counters["errors"] >= 1


def test_an_oversize_remote_payload_is_refused_before_it_is_copied(route, tmp_path):
    d, m = route
    size = (d / "a.lensmap").stat().st_size
    with live(route, tmp_path, overrides={"map.allow_remote_load": True, "map.max_bytes": size + 1000}) as (
            dmn, bus, c, maps):
        assert c.wait(lambda g: len(places(g)) >= 1)
        # over map.max_bytes, under the transport's cap (max(biggest map, 1 MiB) + 64 KiB)
        replies = bus.get("lensd/h1/map/load", payload=b"\0" * (size + 5000), timeout=5)
        assert replies and not replies[0].ok
        err = protocol.decode(replies[0].payload, protocol.SCHEMA_ERROR)
        assert err["error"] == "too_large" and "over the limit" in err["reason"]
        ok = bus.get("lensd/h1/map/load", payload=(d / "b.lensmap").read_bytes(), timeout=10)
        assert ok and ok[0].decode(protocol.SCHEMA_MAP)["event"] == "loaded"


def test_a_remote_map_with_a_bad_sequence_length_is_rejected_with_a_reply(route, tmp_path):
    d, m = route
    bad = mapfile.dumps(dataclasses.replace(m, matching=dict(m.matching, sequence_length=-1)))
    with live(route, tmp_path, overrides={"map.allow_remote_load": True}) as (dmn, bus, c, maps):
        assert c.wait(lambda g: len(places(g)) >= 1)
        r = bus.get("lensd/h1/map/load", payload=bad, timeout=10)
        n = len(places(c.got))
        assert c.wait(lambda g: len(places(g)) >= n + 2)
    msg = r[0].decode(protocol.SCHEMA_MAP)
    assert msg["event"] == "rejected" and "sequence_length" in msg["reason"]


def test_a_reload_names_the_settings_that_need_a_restart():
    from lensd.daemon.service import needs_restart

    old = load_config(None, {})
    new = load_config(None, {"track.enabled": True, "map.allow_remote_load": True, "matcher.top_k": 3})
    assert needs_restart(old, new) == ["track.enabled", "map.allow_remote_load"]  # top_k applies at once
    assert needs_restart(old, old) == []
