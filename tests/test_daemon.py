"""End-to-end: the daemon as a subprocess on loopback, a zenoh subscriber in the test."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import HOST_SLOWNESS, Collector, collect, connect_when_up, free_port, places, start_daemon, stop

from lensd.bus import protocol
from lensd.bus.session import Bus
from lensd.config import ZenohConfig
from lensd.io import mapfile, synth
from lensd.io.eventfiles import write_events_npz
from lensd.maps.demo import train_route_map


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    """A short synthetic route: a trained map, a second map, and query events."""
    d = tmp_path_factory.mktemp("route")
    pair = synth.generate_route(synth.RouteConfig(seed=3, duration_s=20.0))
    m = train_route_map(pair, sequence_length=3)
    m2 = train_route_map(pair, seed=1, sequence_length=3)
    mapfile.save(m, d / "a.lensmap")
    mapfile.save(m2, d / "b.lensmap")
    write_events_npz(d / "query.npz", pair.query.events)
    return d, m.map_id, m2.map_id


def test_places_arrive_with_increasing_seq_and_sigterm_exits_cleanly(route, tmp_path):
    d, map_a, _ = route
    t0 = time.monotonic()
    p, port, _ = start_daemon(d, tmp_path)
    try:
        with connect_when_up(port) as bus:
            t_up = time.monotonic() - t0  # this host's speed, as the daemon's own start measures it
            got = collect(bus, "lensd/r1/**", lambda g: len(places(g)) >= 8 and any(k.endswith("/power") for k, _ in g))
            status = [r.decode(protocol.SCHEMA_STATUS) for r in bus.get("lensd/r1/status", timeout=3)]
    finally:
        rc, dt, out = stop(p)
    pl = places(got)
    assert len(pl) >= 8, out
    seqs = [m["seq"] for m in pl]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert np.all(np.diff(seqs) == 1)
    assert all(m["map_id"] == map_a and m["robot_id"] == "r1" for m in pl)
    assert {m["status"] for m in pl} <= {"ok", "warming_up", "no_estimate"}
    assert any(m["status"] == "ok" and m["place"] is not None for m in pl)
    bins = [m["bin"] for m in pl]
    assert np.all(np.diff(bins) == 1)
    assert status and status[0]["state"] == "running" and status[0]["map"]["map_id"] == map_a
    assert any(k.endswith("/power") for k, _ in got)
    assert rc == 0, out
    # prompt: the current bin and goodbye, within 2 s, or on a slower host (aarch64 under
    # emulation: 5.9 s) within what starting took there (the same kind of work: the
    # interpreter, zenoh, the software chip)
    assert dt < max(2.0, t_up), f"SIGTERM took {dt:.2f} s (the start {t_up:.2f} s)"


def test_dropped_map_swaps_without_gap_and_corrupt_map_is_rejected(route, tmp_path):
    d, map_a, map_b = route
    p, port, maps = start_daemon(d, tmp_path)
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 3)
            # a corrupt map: rejected, the old one keeps serving
            data = bytearray((d / "b.lensmap").read_bytes())
            data[200] ^= 0xFF
            (maps / "broken.lensmap").write_bytes(bytes(data))
            assert c.wait(lambda g: any(k.endswith("map/event") and m["event"] == "rejected" for k, m in g))
            # a good one, written by rename as a map tool must
            tmp = maps / ".b.tmp"
            shutil.copy(d / "b.lensmap", tmp)
            os.replace(tmp, maps / "b.lensmap")
            assert c.wait(lambda g: sum(1 for k, m in g if k.endswith("/place") and m["map_id"] == map_b) >= 3)
            got = list(c.got)
    finally:
        rc, _, out = stop(p)
    events = [m for k, m in got if k.endswith("map/event")]
    rejected = [e for e in events if e["event"] == "rejected"]
    loaded = [e for e in events if e["event"] == "loaded"]
    assert rejected and "broken.lensmap" in rejected[0]["origin"] and rejected[0]["reason"], events
    assert loaded and loaded[-1]["map_id"] == map_b and loaded[-1]["swap_ms"] < 1000
    pl = places(got)
    seqs = [m["seq"] for m in pl]
    assert np.all(np.diff(seqs) == 1), seqs  # no bin lost across the rejection or the swap
    ids = [m["map_id"] for m in pl]
    first_b = ids.index(map_b)
    assert set(ids[:first_b]) == {map_a} and set(ids[first_b:]) == {map_b}
    assert rc == 0, out


@pytest.mark.parametrize("text,named", [
    ("[matcher]\ntop_k = 0\n", "matcher.top_k"),  # out of range
    ("[matcher]\nsequence_lenght = 4\n", "sequence_lenght"),  # unknown key
], ids=["bad-value", "unknown-key"])
def test_bad_config_exits_78(tmp_path, text, named):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    r = subprocess.run([sys.executable, "-m", "lensd", "run", "--config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 78
    assert named in r.stderr


def test_fleet_through_a_router_seen_by_watch_all(route, tmp_path):
    """Two daemons (two robot ids) on one router; `lensd watch all --connect` sees both,
    and each robot's liveliness going away when it stops."""
    import json

    d, _, _ = route
    rport = free_port()
    router = Bus.open(ZenohConfig(mode="router", listen=(f"tcp/127.0.0.1:{rport}",), connect=(), scouting=False))
    procs = []
    try:
        for robot in ("alpha", "beta"):
            procs.append(start_daemon(d, tmp_path, robot=robot, extra=("--connect", f"tcp/127.0.0.1:{rport}"))[0])
        env = dict(os.environ, LENSD_CACHE_DIR=str(tmp_path / "cache"))
        watch = subprocess.Popen([sys.executable, "-m", "lensd", "watch", "all", "--connect", f"tcp/127.0.0.1:{rport}",
                                  "--json", "--duration", str(25 * HOST_SLOWNESS)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        lines: list[dict] = []
        import threading

        def reader():
            for raw in watch.stdout:
                try:
                    lines.append(json.loads(raw))
                except ValueError:
                    pass

        th = threading.Thread(target=reader, daemon=True)
        th.start()

        def seen(robot):
            return any(x.get("key", "").startswith(f"lensd/{robot}/place") for x in lines)

        t0 = time.monotonic()
        while time.monotonic() - t0 < 20 * HOST_SLOWNESS and not (seen("alpha") and seen("beta")):
            time.sleep(0.1)
        assert seen("alpha") and seen("beta"), lines[-5:]
        rc, _, out = stop(procs[1])  # beta stops
        assert rc == 0, out
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10 * HOST_SLOWNESS and not any(
                x.get("key") == "lensd/beta/alive" and x.get("alive") is False for x in lines):
            time.sleep(0.1)
        assert any(x.get("key") == "lensd/beta/alive" and x.get("alive") is False for x in lines)
        assert not any(x.get("key") == "lensd/alpha/alive" and x.get("alive") is False for x in lines)
        watch.terminate()
        watch.wait(timeout=10)
    finally:
        for p in procs:
            if p.poll() is None:
                stop(p)
        router.close()


def test_map_push_and_sighup(route, tmp_path):
    d, map_a, map_b = route
    p, port, maps = start_daemon(d, tmp_path, extra=("--allow-remote-load",))
    env = dict(os.environ, LENSD_CACHE_DIR=str(tmp_path / "cache"))
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 2)
            # a corrupt map over the wire is refused locally, before sending
            bad = tmp_path / "bad.lensmap"
            bad.write_bytes(b"LENSMAP\x00garbage")
            r = subprocess.run([sys.executable, "-m", "lensd", "map", "push", str(bad), "r1", "--connect",
                                f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, env=env, timeout=60)
            assert r.returncode != 0 and "lensd:" in r.stderr
            r = subprocess.run([sys.executable, "-m", "lensd", "map", "push", str(d / "b.lensmap"), "r1", "--connect",
                                f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, env=env, timeout=60)
            assert r.returncode == 0, r.stdout + r.stderr
            assert map_b in r.stdout and "loaded" in r.stdout
            assert c.wait(lambda g: any(k.endswith("/place") and m["map_id"] == map_b for k, m in g))
            # SIGHUP: maps re-read from the directory (here: a copy of map a) without a restart
            shutil.copy(d / "a.lensmap", maps / "a.lensmap")
            n_before = len(places(c.got))
            p.send_signal(signal.SIGHUP)
            assert c.wait(lambda g: any(k.endswith("/place") and m["map_id"] == map_a for k, m in g[n_before:]))
            assert p.poll() is None
            seqs = [m["seq"] for m in places(c.got)]
            assert np.all(np.diff(seqs) == 1)
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out


def test_remote_map_load_is_off_unless_enabled(route, tmp_path):
    d, _, _ = route
    p, port, _ = start_daemon(d, tmp_path)
    try:
        with connect_when_up(port) as bus:
            Collector(bus, "lensd/r1/place").wait(lambda g: len(g) >= 1)
            replies = bus.get("lensd/r1/map/load", payload=(d / "b.lensmap").read_bytes(), timeout=2)
            assert replies == []  # nobody serves map/load
            info = bus.get("lensd/r1/map", timeout=3)
            assert info and info[0].decode()["map_id"]
            raw = bus.get("lensd/r1/map", params={"format": "bytes"}, timeout=3)
            assert raw and mapfile.loads(raw[0].payload).map_id == info[0].decode()["map_id"]
    finally:
        stop(p)


def test_systemd_notify_protocol(route, tmp_path):
    """READY=1 once localising, WATCHDOG=1 at half of WATCHDOG_USEC, STOPPING=1 on SIGTERM."""
    d, _, _ = route
    sock_path = tmp_path / "notify.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(str(sock_path))
    srv.settimeout(0.2)
    os.environ["NOTIFY_SOCKET"] = str(sock_path)
    os.environ["WATCHDOG_USEC"] = "400000"
    try:
        p, port, _ = start_daemon(d, tmp_path)
    finally:
        del os.environ["NOTIFY_SOCKET"], os.environ["WATCHDOG_USEC"]
    msgs: list[str] = []
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30 and sum("WATCHDOG=1" in m for m in msgs) < 3:
            try:
                msgs.append(srv.recv(4096).decode())
            except socket.timeout:
                pass
        rc, _, out = stop(p)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2:
            try:
                msgs.append(srv.recv(4096).decode())
            except socket.timeout:
                break
    finally:
        srv.close()
    joined = "\n".join(msgs)
    assert "READY=1" in joined
    assert sum("WATCHDOG=1" in m for m in msgs) >= 3
    assert "STOPPING=1" in joined
    assert rc == 0, out


def test_a_vanished_device_is_reported_and_reopened(route, tmp_path):
    """In process: a device that dies mid-run. The daemon keeps the bus up, says so in its
    status, reopens the device and goes on localising; nothing crashes."""
    import threading

    from lensd.config import load_config
    from lensd.daemon import service as daemon
    from lensd.devices.sim import DeviceError, SimDevice, source_from_events
    from lensd.io.eventfiles import read_events

    d, map_a, _ = route
    ev = read_events(d / "query.npz")
    opened = []

    class Flaky(SimDevice):
        def read(self, timeout_s):
            if len(opened) == 1 and self._t_dev >= 3_000_000:
                raise DeviceError("USB device vanished")
            return super().read(timeout_s)

    def fake_open(cfg):
        if len(opened) == 1 and not getattr(fake_open, "allowed", False):
            fake_open.allowed = True  # the first reopen attempt fails, the next works
            raise DeviceError("not back yet")
        dev = Flaky(source_from_events(ev, loop=True, description="flaky"), speed=10.0)
        opened.append(dev)
        return dev

    port = free_port()
    cfg = load_config(None, {"robot_id": "flaky", "zenoh.listen": [f"tcp/127.0.0.1:{port}"], "map.file": str(d / "a.lensmap"),
                             "map.dir": str(tmp_path / "maps"), "zenoh.status_period_s": 0.5})
    dmn = daemon.Daemon(cfg, device_factory=fake_open)  # handed in, not patched
    th = threading.Thread(target=dmn.run, daemon=True)
    th.start()
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/flaky/**")
            assert c.wait(lambda g: any(k.endswith("/status") and (m.get("last_error") or "").startswith("device lost")
                                        for k, m in g), timeout=30)
            assert c.wait(lambda g: any(k.endswith("/status") and "reopened" in (m.get("last_error") or "") for k, m in g),
                          timeout=30)
            n = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n + 3, timeout=30)  # localising again
            st = [r.decode() for r in bus.get("lensd/flaky/status", timeout=3)]
            assert st and st[0]["counters"]["errors"] >= 1
    finally:
        dmn.stop_requested.set()
        th.join(timeout=10)
    assert not th.is_alive()
    assert len(opened) == 2


def test_a_bad_map_at_start_is_an_error_not_the_demo(tmp_path):
    """An explicitly given map that is corrupt stops the start (exit 65, EX_DATAERR) with
    the reason, rather than the daemon quietly localising on the demo map."""
    from lensd.core.events import EVENT_DTYPE

    bad = tmp_path / "bad.lensmap"
    bad.write_bytes(b"LENSMAP\x00" + b"\x00" * 40)
    ev = np.zeros(10, EVENT_DTYPE)
    ev["t"] = np.arange(10) * 1000
    write_events_npz(tmp_path / "ev.npz", ev)
    env = dict(os.environ, LENSD_CACHE_DIR=str(tmp_path / "cache"))
    (tmp_path / "none").mkdir()  # an empty map directory (a missing one is refused, exit 2)
    r = subprocess.run([sys.executable, "-m", "lensd", "run", "--map", str(bad), "--map-dir", str(tmp_path / "none"),
                        "--listen", f"tcp/127.0.0.1:{free_port()}", "--device", "sim", "--source", "events",
                        "--source-path", str(tmp_path / "ev.npz")],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 65, r.stderr
    assert "bad.lensmap" in r.stderr and "no usable map" in r.stderr
    assert not (tmp_path / "cache").exists()  # no demo map was built in its place


def test_sighup_applies_a_changed_config_and_survives_a_bad_one(route, tmp_path):
    d, _, _ = route
    cfg = tmp_path / "lensd.toml"
    cfg.write_text("[matcher]\nsequence_length = 3\n")
    p, port, _ = start_daemon(d, tmp_path, extra=("--config", str(cfg)))
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: any(k.endswith("/place") and m["sequence_length"] == 3 for k, m in g))
            cfg.write_text("[matcher]\nsequence_length = 5\n")
            p.send_signal(signal.SIGHUP)
            assert c.wait(lambda g: any(k.endswith("/place") and m["sequence_length"] == 5 for k, m in g))
            cfg.write_text("[matcher]\nsequence_length = -1\n")  # invalid: refused, old config kept
            p.send_signal(signal.SIGHUP)
            assert c.wait(lambda g: any(k.endswith("/status") and "reload refused" in (m.get("last_error") or "")
                                        for k, m in g))
            n = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n + 2)
            assert places(c.got)[-1]["sequence_length"] == 5
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out


def test_remote_map_load_refuses_garbage_with_the_reason(route, tmp_path):
    d, map_a, _ = route
    p, port, _ = start_daemon(d, tmp_path, extra=("--allow-remote-load",))
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: len(places(g)) >= 2)
            replies = bus.get("lensd/r1/map/load", payload=b"LENSMAP\x00" + bytes(range(256)) * 4, timeout=5)
            assert len(replies) == 1
            r = replies[0]
            msg = r.decode(protocol.SCHEMA_MAP) if r.ok else None
            reason = msg["reason"] if msg else r.error_reason()
            assert (msg is None or msg["event"] == "rejected") and reason
            empty = bus.get("lensd/r1/map/load", timeout=5)  # no payload at all
            assert len(empty) == 1 and not empty[0].ok and "payload" in empty[0].error_reason()
            n = len(places(c.got))
            assert c.wait(lambda g: len(places(g)) >= n + 2)
            assert all(m["map_id"] == map_a for m in places(c.got))
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out


def test_pose_track_on_the_bus_reset_by_a_swap_and_retuned_by_sighup(route, tmp_path):
    """track.enabled: one lensd.pose/1 per bin that the protocol decoder accepts, the
    latest-value query answers it, a map swap starts the track again, SIGHUP retunes it."""
    pytest.importorskip("filterpy", reason="the pose track needs filterpy (pip install 'lensd[track]')")
    d, map_a, map_b = route
    cfg = tmp_path / "lensd.toml"
    cfg.write_text("[matcher]\nsequence_length = 3\n[track]\nenabled = true\n")
    p, port, maps = start_daemon(d, tmp_path, extra=("--config", str(cfg)))

    def poses(g):
        return [m for k, m in g if k.endswith("/pose")]

    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")  # Collector decodes: every message passed the decoder
            assert c.wait(lambda g: any(m["status"] == "tracking" for m in poses(g)), timeout=60)
            latest = [r.decode(protocol.SCHEMA_POSE) for r in bus.get("lensd/r1/pose", timeout=3)]
            status = [r.decode(protocol.SCHEMA_STATUS) for r in bus.get("lensd/r1/status", timeout=3)]
            shutil.copy(d / "b.lensmap", maps / ".b.tmp")
            os.replace(maps / ".b.tmp", maps / "b.lensmap")
            assert c.wait(lambda g: sum(m["map_id"] == map_b for m in poses(g)) >= 2)
            cfg.write_text("[matcher]\nsequence_length = 3\n[track]\nenabled = true\nprocess_noise = 0.4\n")
            p.send_signal(signal.SIGHUP)
            assert c.wait(lambda g: any(k.endswith("/status") and (m.get("track") or {}).get("process_noise") == 0.4
                                        for k, m in g))
            got = list(c.got)
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out
    ps = poses(got)
    assert all(m["schema"] == protocol.SCHEMA_POSE for m in ps)
    assert np.all(np.diff([m["seq"] for m in ps]) == 1)
    bins_place = [m["bin"] for k, m in got if k.endswith("/place")]
    bins_pose = [m["bin"] for m in ps]
    assert set(bins_pose) <= set(bins_place) and len(bins_place) - len(bins_pose) <= 1  # one per bin
    tracking = [m for m in ps if m["status"] == "tracking"]
    assert tracking[0]["units"] == "m" and len(tracking[0]["position"]) == 2 and len(tracking[0]["covariance"]) == 4
    assert tracking[0]["place"] is not None and tracking[0]["measurement"]["reason"] in ("accepted", "gated", "initialised")
    assert latest and latest[0]["map_id"] == map_a
    assert status and status[0]["track"]["enabled"] is True and status[0]["track"]["reason"] is None
    first_b = next(m for m in ps if m["map_id"] == map_b)
    assert first_b["status"] == "initialising" and first_b["position"] is None


# --- ROS 2 output (lensd.ros.formats, lensd.daemon.rosout) ----------------------------------------------------

class _RawCollector(Collector):
    """(key, payload, attachment) of every sample on a key expression, from the client's session."""

    def __init__(self, bus: Bus, keyexpr: str):
        self.got: list = []
        self._sub = bus.session.declare_subscriber(keyexpr, lambda s: self.got.append(
            (str(s.key_expr), s.payload.to_bytes(), None if s.attachment is None else s.attachment.to_bytes())))


def test_ros_output_of_a_running_daemon_is_decoded_by_rosbags(route, tmp_path):
    """`lensd run` with [ros] on (rmw_zenoh, Jazzy, domain 0): diagnostics arrive on the rmw_zenoh
    key with the 33-byte attachment and rosbags decodes them; the status says the output is on;
    with no pose track on main yet, no pose is published (and the status says so)."""
    from lensd.ros import formats as ros

    d, map_a, _ = route
    cfg = tmp_path / "ros.toml"
    cfg.write_text('[ros]\nenabled = true\ndistro = "jazzy"\ndomain_id = 0\nnamespace = "/bot1"\n'
                   '[zenoh]\nstatus_period_s = 0.5\n')
    p, port, _ = start_daemon(d, tmp_path, robot="rosbot", extra=("--config", str(cfg)))
    codec = ros.Codec(ros.load_typestore("jazzy"), "jazzy")
    diag_key = f"0/diagnostics/diagnostic_msgs::msg::dds_::DiagnosticArray_/{codec.type_hash(ros.DIAGNOSTICS_TYPE)}"
    try:
        with connect_when_up(port) as bus:
            raw = _RawCollector(bus, "0/**")
            assert raw.wait(lambda g: len([x for x in g if x[0] == diag_key]) >= 2), raw.got
            diags = [x for x in raw.got if x[0] == diag_key]
            seqs = [ros.parse_attachment(att)[0] for _k, _p, att in diags]
            assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
            m = codec.decode(diags[-1][1], ros.DIAGNOSTICS_TYPE)
            kv = {v.key: v.value for v in m.status[0].values}
            assert kv["map_id"] == map_a and kv["device_backend"] == "sim" and m.status[0].level == ros.LEVEL_OK
            assert not [x for x in raw.got if "PoseWithCovarianceStamped" in x[0]]  # no track, no pose
            (st,) = [r.decode() for r in bus.get("lensd/rosbot/status", timeout=3)]
            assert st["ros"]["enabled"] and st["ros"]["diagnostics"] >= 2 and st["ros"]["pose_source"] is False
            assert st["ros"]["pose_topic"] == "/bot1/lensd/pose"
            tokens = {str(r.ok.key_expr) for r in bus.session.liveliness().get("@ros2_lv/0/**", timeout=2) if r.ok}
            assert any(t.endswith("/NN/%/%bot1/lensd") for t in tokens)
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out
    assert "ROS 2 output on" in out


def test_ros_output_publishes_the_pose_a_track_hands_it(route, tmp_path):
    """In process, with a stand-in pose track (an Output named "track", shaped like the pose
    track's: a ``last`` pose with ``t`` and ``body()``): the daemon adds the ROS output after
    it; one pose a bin while tracking, none while lost, stamped with the wall clock; decoded
    by rosbags."""
    import threading
    from dataclasses import dataclass

    from lensd.config import load_config
    from lensd.daemon import service as daemon
    from lensd.ros import formats as ros

    @dataclass
    class StandInPose:
        t: float
        fields: dict

        def body(self):
            return self.fields

    class StandInTrack(daemon.Output):
        """Every other bin 'lost'; otherwise the place's position, heading along +x."""
        name = "track"
        last = None

        def on_estimate(self, est, loaded):
            lost = est.bin % 2 == 1 or est.position is None
            self.last = StandInPose(est.bin_end_us / 1e6, protocol.pose_body(
                status="lost" if lost else "tracking", position=None if lost else est.position,
                covariance=None if lost else [0.5, 0.0, 0.0, 0.5], place=est.place, map_id=est.map_id,
                heading=0.0, heading_var=0.1))

    d, _map_a, _ = route
    port = free_port()
    cfg = load_config(None, {"robot_id": "posebot", "zenoh.listen": [f"tcp/127.0.0.1:{port}"], "map.file": str(d / "a.lensmap"),
                             "map.dir": str(tmp_path / "maps"), "device.backend": "sim", "device.sim.source": "events",
                             "device.sim.path": str(d / "query.npz"), "device.sim.speed": 10.0, "device.sim.loop": True,
                             "ros.enabled": True, "ros.distro": "kilted", "ros.domain_id": 3})
    dmn = daemon.Daemon(cfg, outputs=[StandInTrack()])
    assert [o.name for o in dmn.outputs] == ["track", "ros"]
    th = threading.Thread(target=dmn.run, daemon=True)
    th.start()
    codec = ros.Codec(ros.load_typestore("kilted"), "kilted")
    pose_key = f"3/lensd/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/{codec.type_hash(ros.POSE_TYPE)}"
    try:
        with connect_when_up(port) as bus:
            raw = _RawCollector(bus, pose_key)
            assert raw.wait(lambda g: len(g) >= 3)
            t_now = time.time()
            for _k, payload, att in raw.got:
                seq, ts_ns, gid = ros.parse_attachment(att)
                m = codec.decode(payload, ros.POSE_TYPE)
                stamp = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                assert abs(stamp - t_now) < 30 and m.header.frame_id == "map" and m.pose.covariance[35] == 0.1
            assert [ros.parse_attachment(a)[0] for _k, _p, a in raw.got] == list(range(1, len(raw.got) + 1))
            # the poses are the positions of the map's places, as the stand-in track passed them on
            positions = {tuple(map(float, pl.position)) for pl in mapfile.load(d / "a.lensmap").places if pl.position}
            got_xy = set()
            for _k, payload, _a in raw.got:
                pp = codec.decode(payload, ros.POSE_TYPE).pose.pose.position
                got_xy.add((pp.x, pp.y))
            assert got_xy and got_xy <= positions
            st = dmn.status_body(rates={"bins_per_s": 0.0, "input_events_per_s": 0.0, "output_spikes_per_s": 0.0})
            assert st["ros"]["pose"] >= 3 and st["ros"]["pose_skipped"] >= 1 and st["ros"]["pose_source"] is True
            assert st["ros"]["no_pose_bins"] == 0  # every bin's pose was that bin's
    finally:
        dmn.stop_requested.set()
        th.join(timeout=10)
    assert not th.is_alive()


def test_a_foreground_daemon_exits_when_its_terminal_hangs_up_and_reloads_on_kill_hup(route, tmp_path):
    """issue 19: a foreground `lensd run` whose terminal closed kept running (and its port):
    the hangup's SIGHUP was taken as a reload. kill -HUP with the terminal there still reloads."""
    import fcntl
    import pty
    import select
    import termios

    d, _, _ = route
    port = free_port()
    maps = tmp_path / "maps"
    maps.mkdir()
    master, slave = pty.openpty()

    def own_terminal():  # a session of its own, with the pty as its controlling terminal
        os.setsid()
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    env = dict(os.environ, LENSD_CACHE_DIR=str(tmp_path / "cache"), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "lensd", "run", "--robot-id", "r1", "--listen", f"tcp/127.0.0.1:{port}", "--no-scouting",
           "--map", str(d / "a.lensmap"), "--map-dir", str(maps), "--device", "sim", "--source", "events",
           "--source-path", str(d / "query.npz"), "--speed", "10", "--loop"]
    p = subprocess.Popen(cmd, env=env, stdin=slave, stdout=slave, stderr=slave, preexec_fn=own_terminal, close_fds=True)
    os.close(slave)
    said = b""

    def read_until(text: bytes, timeout: float = 30.0) -> bool:
        nonlocal said
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            r, _, _ = select.select([master], [], [], 0.2)
            if r:
                try:
                    said += os.read(master, 65536)
                except OSError:
                    return False
            if text in said:
                return True
        return False

    try:
        assert read_until(b"map loaded"), said[-2000:]
        p.send_signal(signal.SIGHUP)  # kill -HUP: the terminal is there: a reload, the daemon stays
        assert read_until(b"configuration reloaded"), said[-2000:]
        assert p.poll() is None
        t0 = time.monotonic()
        os.close(master)  # the terminal goes away: the kernel hangs it up and sends SIGHUP
        master = -1
        rc = p.wait(timeout=15)
        assert rc == 0 and time.monotonic() - t0 < 10
        with socket.socket() as s:  # and its port is free again
            s.bind(("127.0.0.1", port))
    finally:
        if master >= 0:
            os.close(master)
        if p.poll() is None:
            p.kill()
            p.wait()


def test_ctrl_c_during_the_first_starts_demo_build_stops_within_a_second(tmp_path):
    """issue 19: Ctrl-C during the demo build was deferred, silently, until the build ended."""
    import select

    env = dict(os.environ, LENSD_CACHE_DIR=str(tmp_path / "cache"), PYTHONUNBUFFERED="1")
    (tmp_path / "maps").mkdir()
    p = subprocess.Popen([sys.executable, "-m", "lensd", "run", "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-scouting",
                          "--map-dir", str(tmp_path / "maps")], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    said = b""
    try:
        t_end = time.monotonic() + 60 * HOST_SLOWNESS
        while b"building the demo route" not in said and time.monotonic() < t_end:
            if select.select([p.stdout], [], [], 0.2)[0]:
                said += os.read(p.stdout.fileno(), 65536)
        assert b"building the demo route" in said, said[-2000:]
        time.sleep(1.0)
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    text = (said + out).decode(errors="replace")
    # within a second on a host of the reference speed: the build looks at the stop between steps
    assert p.returncode == 0 and took < 1.5 * HOST_SLOWNESS, (p.returncode, took, HOST_SLOWNESS, text[-2000:])
    assert "the demo build stops at its next step" in text and "stopped during the demo build" in text
