"""The daemon on an atlas: the segment the robot is on stays on the chip, the next one is
prepared ahead and swapped in inside the overlap, with gap-free seq and bins and the pose
track kept (not reset) across the seam; an atlas refused at load names the segment."""
from __future__ import annotations

import threading

import numpy as np
import pytest
from helpers import HOST_SLOWNESS, Collector, free_port

from lensd.bus import protocol
from lensd.bus.session import Bus
from lensd.config import ZenohConfig, load_config
from lensd.daemon.service import Daemon
from lensd.devices.sim import SimDevice, source_from_events
from lensd.io import atlas as atlasfile
from lensd.io import synth
from lensd.maps.demo import train_route_atlas


@pytest.fixture(scope="module")
def atlas_route(tmp_path_factory):
    d = tmp_path_factory.mktemp("atlas")
    pair = synth.generate_route(synth.RouteConfig(seed=4, duration_s=30.0))
    at = train_route_atlas(pair, segment_places=16, sequence_length=3)
    atlasfile.save(at, d / "route.lensatlas")
    return d, at, pair


def _held(m, events, n_bins: int = 32) -> set[int]:
    """The query bins segment ``m``'s matcher holds as stops: its place-layer total on the
    software Speck (fresh state per run, as the Warmer computes it) at or below its gate."""
    from lensd.core import matching
    from lensd.daemon.atlas import host_scores

    _, act = host_scores(m, events, n_bins * m.preprocessing.bin_us, n_bins)
    gate, _ = matching.activity_gate(m.calibration["place_activity"])
    return {int(k) for k in np.flatnonzero(act <= gate)}


def run_daemon(path, pair, tmp_path, *, robot, bins, track=True, events=None, extra=None, speed=20.0):
    port = free_port()
    bus = Bus.open(ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), scouting=False))
    c = Collector(bus, f"lensd/{robot}/**")
    maps = tmp_path / "maps"
    maps.mkdir(exist_ok=True)
    cfg = load_config(None, {"robot_id": robot, "zenoh.listen": [f"tcp/127.0.0.1:{free_port()}"],
                             "zenoh.connect": [f"tcp/127.0.0.1:{port}"], "map.file": str(path),
                             "map.dir": str(maps), "map.poll_s": 0.1, "zenoh.status_period_s": 0.5,
                             "track.enabled": track, **(extra or {})})
    ev = pair.query.events if events is None else events
    dmn = Daemon(cfg, device_factory=lambda cfg: SimDevice(source_from_events(ev, loop=False, description="q"),
                                                           speed=speed))
    th = threading.Thread(target=dmn.run, daemon=True)
    th.start()
    try:
        c.wait(lambda g: sum(k.endswith("/place") for k, _ in g) >= bins, timeout=30)
    finally:
        dmn.stop_requested.set()
        th.join(timeout=10)
        bus.close()
    return dmn, c.got


def test_segments_swap_inside_the_overlap_without_gaps_and_the_track_goes_on(atlas_route, tmp_path):
    d, at, pair = atlas_route
    assert len(at.segments) >= 3
    # 5x on a host of the reference speed: a bin every 200 ms, time for the Warmer's thread
    # to finish within the bin it starts in (at 20x the swap can slip into the route's
    # quiet last bins)
    dmn, got = run_daemon(d / "route.lensatlas", pair, tmp_path, robot="atl1", bins=26, speed=5.0 / HOST_SLOWNESS)
    places = [m for k, m in got if k.endswith("/place")]
    poses = [m for k, m in got if k.endswith("/pose")]
    events = [m for k, m in got if k.endswith("/map/event")]
    assert [m["seq"] for m in places] == list(range(places[0]["seq"], places[0]["seq"] + len(places)))
    assert [m["bin"] for m in places] == list(range(places[0]["bin"], places[0]["bin"] + len(places)))
    segs = [m["segment"] for m in places]
    assert all(m["atlas_id"] == at.atlas_id for m in places)
    assert all(("atlas_place" in m) == (m["status"] == "ok") for m in places)  # optional: absent unless ok
    swaps = [m for m in events if m["event"] == "segment"]
    assert len(swaps) >= 1 and dmn.counters.get("segment_swaps", 0) == len(swaps)
    assert max(segs) >= 1 and segs == sorted(segs)  # forward drive: segments in order
    for j in range(1, len(places)):
        if segs[j] != segs[j - 1]:  # the first bin on the new segment: the robot inside the overlap
            a, b = at.segments[segs[j - 1]], at.segments[segs[j]]
            prev = [m["atlas_place"] for m in places[max(0, j - 4):j] if m.get("atlas_place") is not None]
            assert prev and all(b.first - 3 <= p <= a.stop + 3 for p in prev[-1:])
    first_on_new = [places[j] for j in range(1, len(places)) if segs[j] != segs[j - 1]]
    # warmed on the host with the kept bins: the new segment's matcher has every driving bin
    # of the last L + 1 from its first bin (a bin its gate holds is a stop to it: the route's
    # quiet last seconds, where a swap lands when a loaded host runs the Warmer late)
    for m in first_on_new:
        L, b = m["sequence_length"], m["bin"]
        driving = sum(k not in _held(at.segments[m["segment"]].map, pair.query.events) for k in range(b - L, b + 1))
        assert m["bins_seen"] >= min(L, driving), (m["bin"], m["segment"], m["bins_seen"], driving)
        assert m["warmup"] == (m["bins_seen"] < L)
    assert any(not m["warmup"] for m in first_on_new)  # at least one swap while driving
    # the warming ran on the Warmer's thread, one job per seam swap, none on the loop thread
    assert dmn.warmer.jobs >= len(swaps) and dmn.counters.get("warm_on_loop", 0) == 0
    assert dmn.counters.get("warm_thread_cpu_ms", 0) >= 0 and dmn.counters.get("handover_cpu_ms", 0) >= 0
    ok = [m for m in places if m["status"] == "ok"]
    assert all(m["atlas_place"] == m["place"] + at.segments[m["segment"]].first for m in ok)
    # the pose track was not reset at a seam: no "initialising" after it first tracked
    status = [p["status"] for p in poses]
    first_tracking = status.index("tracking")
    assert "initialising" not in status[first_tracking:]
    seam_bins = {m["bin"] for m, prev in zip(places[1:], places) if m["segment"] != prev["segment"]}
    around = [p for p in poses if any(abs(p["bin"] - b) <= 2 for b in seam_bins)]
    assert around and all(p["status"] == "tracking" for p in around)
    pl = [p["place"] for p in around if p["place"] is not None]
    assert np.all(np.abs(np.diff(pl)) < 4)  # the pose stays continuous across the seam
    st = dmn.status_body(rates={"bins_per_s": 0.0, "input_events_per_s": 0.0, "output_spikes_per_s": 0.0})
    assert st["map"]["atlas_id"] == at.atlas_id and "segment" in st["map"]
    protocol.validate(protocol.stamp(st, protocol.SCHEMA_STATUS, "r1", 0))


def test_a_robot_turning_back_across_a_seam_gets_the_earlier_segment_back(atlas_route):
    from lensd.maps.atlas import SeamPilot

    _, at, _ = atlas_route
    pilot = SeamPilot(at)
    seam = pilot.seams[0]
    path = list(np.arange(seam - 8, seam + 6, 1.0)) + list(np.arange(seam + 6, seam - 10, -1.0))
    k, seen = 0, []
    for p in path:
        k = pilot.target(k, p)
        seen.append((p, k))
    assert {k for _, k in seen} == {0, 1}
    for p, k in seen:  # on the segment in use the position is always covered, a window inside
        s = at.segments[k]
        assert s.first + 3 <= p <= s.stop - 3


def test_a_track_carried_off_its_segment_is_moved_by_the_periodic_check(atlas_route, tmp_path):
    """The robot drives 9 s of segment 0's stretch, then the sensor sees the end of the route
    (a closed route run past the atlas's end: the track is not lost, it is on the wrong
    segment); the check over every kept bin (atlas.verify) moves it to the last segment."""
    d, at, pair = atlas_route
    ev = pair.query.events
    head = ev[ev["t"] < 9_000_000]
    tail = ev[(ev["t"] >= 21_000_000)].copy()
    tail["t"] -= 12_000_000  # the end of the drive right after its first 9 s
    jumped = np.concatenate([head, tail])
    dmn, got = run_daemon(d / "route.lensatlas", pair, tmp_path, robot="atl3", bins=20, events=jumped,
                          speed=4.0 / HOST_SLOWNESS, extra={"atlas.relocalise_after_s": 1000.0})
    events = [m for k, m in got if k.endswith("/map/event")]
    checks = [m for m in events if m["event"] == "relocalised" and m["relocalisation"]["reason"] == "verify"]
    assert checks and checks[0]["relocalisation"]["best_segment"] == len(at.segments) - 1
    assert any(m["event"] == "segment" and m["map"]["segment"] == len(at.segments) - 1 for m in events)
    places = [m for k, m in got if k.endswith("/place")]
    last = len(at.segments) - 1
    moved = [m["bin"] for m in places if m.get("segment") == last]
    # when the check runs depends on the host (a thread held to atlas.verify_cpu_share of a
    # core): from the first bin answered on the last segment on, the answers stay on the
    # route's end stretch
    assert moved and moved[0] <= places[-1]["bin"] - 2
    late = [m for m in places if m["bin"] >= moved[0] and m["status"] == "ok"]
    assert late and all(m["atlas_place"] >= at.segments[-1].first for m in late)
    assert [m["bin"] for m in places] == list(range(places[0]["bin"], places[0]["bin"] + len(places)))


def test_an_atlas_refused_at_load_names_the_segment_and_why(atlas_route, tmp_path):
    from lensd.daemon.maps import MapCandidate, MapLoader, MapWatcher

    d, at, _ = atlas_route
    data = bytearray((d / "route.lensatlas").read_bytes())
    hlen = atlasfile._PREAMBLE.unpack_from(data)[3]
    off = atlasfile._PREAMBLE.size + hlen + len(at.segments[0].data) + len(at.segments[1].data) + 64
    data[off] ^= 0x55
    import hashlib
    body = bytes(data[:-32])
    bad = body + hashlib.sha256(body).digest()
    cfg = load_config(None, {"map.dir": str(tmp_path)})
    out = MapLoader(lambda: cfg, MapWatcher(tmp_path)).prepare(MapCandidate("remote", data=bad))
    assert out.loaded is None and out.reason.startswith("segment 2 (atlas places ")
    good = MapLoader(lambda: cfg, MapWatcher(tmp_path)).prepare(MapCandidate("x", data=bytes((d / "route.lensatlas").read_bytes())))
    assert good.loaded is not None and good.loaded.segment == 0 and good.loaded.summary["segments"] == len(at.segments)


def test_a_robot_woken_up_mid_route_is_relocalised_onto_its_segment(atlas_route, tmp_path):
    d, at, pair = atlas_route
    ev = pair.query.events
    t0 = 19_000_000  # wake up 19 s into the drive: past segment 0 (places 0..15)
    ev = ev[ev["t"] >= t0].copy()
    ev["t"] -= t0
    dmn, got = run_daemon(d / "route.lensatlas", pair, tmp_path, robot="atl2", bins=14, events=ev,
                          speed=4.0 / HOST_SLOWNESS)  # the search's time in bins as on a host of the reference speed
    places = [m for k, m in got if k.endswith("/place")]
    events = [m for k, m in got if k.endswith("/map/event")]
    reloc = [m for m in events if m["event"] == "relocalised"]
    assert reloc and reloc[0]["relocalisation"]["state"] == "found"
    assert reloc[0]["relocalisation"]["tried"] == len(at.segments)  # within the default budget: all searched
    assert any(m["event"] == "segment" and m["map"]["segment"] >= 1 for m in events)
    later = [m for m in places if m.get("segment", 0) >= 1 and m["status"] == "ok"]
    assert later and all(m["atlas_place"] >= at.segments[1].first for m in later)
    assert [m["bin"] for m in places] == list(range(places[0]["bin"], places[0]["bin"] + len(places)))
    st = dmn.status_body(rates={"bins_per_s": 0.0, "input_events_per_s": 0.0, "output_spikes_per_s": 0.0})
    assert st["relocalisation"]["searches"] >= 2 and st["relocalisation"]["cpu_s"] > 0
    # the first search answers from one sequence window (3 bins), a second over the two kept
    # windows (6 bins) confirms it; the robot stays on the segment both found
    assert [(r["relocalisation"]["reason"], r["relocalisation"]["bins"]) for r in reloc[:2]] == [("start", 3), ("confirm", 6)]
    assert reloc[1]["relocalisation"]["best_segment"] == reloc[0]["relocalisation"]["best_segment"]
    assert sum(m["event"] == "segment" for m in events) == 1  # the confirmation moved nothing
