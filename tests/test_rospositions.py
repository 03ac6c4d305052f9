"""Positions recorded beside the events (lensd/rospositions.py, ``lensd record --positions-topic``).

The units take handed-in stand-ins (a bus with one subscription, a wall clock, a log); the
live tests publish CDR Odometry and NavSatFix on the rmw_zenoh key over loopback zenoh
(explicit tcp/127.0.0.1 endpoints, scouting off) while ``lensd record`` runs on the sim
device. No ROS 2 graph takes part: what a real rmw_zenoh or bridge publisher sends is
assumed from the formats in docs/protocol.md ("ROS 2"), not observed.
"""
from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest
from helpers import (
    Collector,
    connect_when_up,
    listening_peer,
    map_events,
    places,
    start_daemon,
    stop,
    teach,
    teach_extra,
)

from lensd.bus.session import Bus, Received
from lensd.cli import main as cli
from lensd.config import RosConfig
from lensd.core.events import EVENT_DTYPE
from lensd.io import mapfile, synth
from lensd.io.eventfiles import write_events_npz
from lensd.io.recording import EventRecorder
from lensd.ros import formats as ros
from lensd.ros import positions as rospositions
from lensd.teach import route

ODOM_DDS = "nav_msgs::msg::dds_::Odometry_"
FIX_DDS = "sensor_msgs::msg::dds_::NavSatFix_"


@pytest.fixture(scope="module")
def codec() -> ros.Codec:
    return ros.Codec(ros.load_typestore("jazzy"), "jazzy")


def _stamp(codec, ns: int) -> Any:
    t = codec.ts.types
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id="odom")


def _pose(codec, x: float, y: float) -> Any:
    t = codec.ts.types
    return t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                       orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))


def odometry_cdr(codec, stamp_ns: int, x: float, y: float) -> bytes:
    t = codec.ts.types
    v = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    msg = t["nav_msgs/msg/Odometry"](
        header=_stamp(codec, stamp_ns), child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(codec, x, y), covariance=np.zeros(36)),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=t["geometry_msgs/msg/Twist"](linear=v, angular=v),
                                                         covariance=np.zeros(36)))
    return bytes(codec.ts.serialize_cdr(msg, "nav_msgs/msg/Odometry", little_endian=True))


def pose_cdr(codec, stamp_ns: int, x: float, y: float) -> bytes:
    t = codec.ts.types
    msg = t["geometry_msgs/msg/PoseStamped"](header=_stamp(codec, stamp_ns), pose=_pose(codec, x, y))
    return bytes(codec.ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped", little_endian=True))


def navsatfix_cdr(codec, stamp_ns: int, lat: float, lon: float, status: int = 0) -> bytes:
    t = codec.ts.types
    msg = t["sensor_msgs/msg/NavSatFix"](
        header=_stamp(codec, stamp_ns), status=t["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
        latitude=lat, longitude=lon, altitude=10.0, position_covariance=np.zeros(9), position_covariance_type=0)
    return bytes(codec.ts.serialize_cdr(msg, "sensor_msgs/msg/NavSatFix", little_endian=True))


# --- units -------------------------------------------------------------------------------------


def test_clock_anchor_maps_wall_time_to_device_time_at_the_device_rate():
    a = rospositions.LiveClock(rate=2.0)
    assert a.device_us(5) is None  # nothing observed yet
    w0 = 1_700_000_000_000_000_000
    a.observe(w0, 500_000)
    assert a.device_us(w0 + 1_000_000_000) == 2_500_000  # 1 s of wall time is 2 s of device time
    assert a.device_us(w0 - 250_000_000) == 0
    a.observe(w0 + 10_000_000_000, 20_600_000)  # the latest pair wins (a slewed host clock)
    assert a.device_us(w0 + 10_000_000_000) == 20_600_000 and a.first == (w0, 500_000)
    assert a.observed_rate() == pytest.approx(2.01)  # and past it, the rate the pairs show


def test_a_clock_running_slower_than_nominal_is_followed_between_pairs():
    # a software Speck at --speed 4 on a host that sustains 1.5x: its clock (held to what it
    # replayed) gains 1.5 s per wall second; stamps between two pairs must not run at 4x
    a = rospositions.LiveClock(rate=4.0)
    w0 = 1_700_000_000_000_000_000
    for k in range(30):
        a.observe(w0 + k * 1_000_000_000, 3_000_000 + k * 1_500_000)
    last_w, last_d = w0 + 29 * 1_000_000_000, 3_000_000 + 29 * 1_500_000
    assert a.observed_rate() == pytest.approx(1.5)
    assert a.device_us(last_w + 500_000_000) == last_d + 750_000
    assert a.anchor().rate == 4.0 and a.anchor().device_us == 3_000_000  # the sidecar's anchor: the first pair
    assert a.anchor(observed=True).rate == pytest.approx(1.5)  # ... and a finished recording's, at its rate


def test_keys_for_rmw_zenoh_and_the_bridge():
    cfg = RosConfig(domain_id=3, namespace="/bot1")
    assert rospositions.subscription(cfg, "odom", "odometry") == ("/bot1/odom", f"3/bot1/odom/{ODOM_DDS}/*")
    assert rospositions.subscription(cfg, "/gps/fix", None) == ("/gps/fix", "3/gps/fix/*/*")
    assert rospositions.kind_of_key(f"3/gps/fix/{FIX_DDS}/RIHS01_ab") == "navsatfix"
    assert rospositions.kind_of_key("3/gps/fix/std_msgs::msg::dds_::String_/x") is None
    bridge = RosConfig(flavour="bridge", namespace="/bot1")
    assert rospositions.subscription(bridge, "/odom", "pose") == ("/odom", "bot1/odom")
    with pytest.raises(ros.RosError, match="--positions-type"):
        rospositions.subscription(bridge, "/odom", None)
    assert rospositions.beside_path("/d/drive.npy") == Path("/d/drive.npy.positions.csv")


def test_fixes_from_each_message_type(codec):
    ns = 1_700_000_000_123_456_789
    for kind, data in (("odometry", odometry_cdr(codec, ns, 1.5, -2.0)), ("pose", pose_cdr(codec, ns, 1.5, -2.0)),
                       ("pose_cov", codec.pose_cdr(ros.pose_fields(ros.PoseInput("tracking", ns, x=1.5, y=-2.0)), "map"))):
        assert rospositions.fix_from_message(kind, codec.decode(data, rospositions.KINDS[kind])) == \
            rospositions.Fix(ns, 1.5, -2.0)
    fix = codec.decode(navsatfix_cdr(codec, ns, -27.47, 153.02), "sensor_msgs/msg/NavSatFix")
    assert rospositions.fix_from_message("navsatfix", fix) == rospositions.Fix(ns, -27.47, 153.02)
    nofix = codec.decode(navsatfix_cdr(codec, ns, -27.47, 153.02, status=-1), "sensor_msgs/msg/NavSatFix")
    assert rospositions.fix_from_message("navsatfix", nofix) is None


class StandinBus:
    """One subscription: records its key and hands samples to the callback when told."""

    def __init__(self) -> None:
        self.key: str | None = None
        self.cb: Any = None
        self.undeclared = False
        self.dropped = 3

    def subscribe(self, key, cb, maxsize=256):
        self.key, self.cb = key, cb
        return self

    def undeclare(self) -> None:
        self.undeclared = True


def test_recorder_writes_device_time_rows_and_counts_what_it_skips(codec, tmp_path):
    w0 = 1_700_000_000_000_000_000
    now = [w0]
    lines: list[tuple[str, dict]] = []
    anchor = rospositions.LiveClock(rate=1.0)
    anchor.observe(w0, 2_000_000)  # device time 2 s at wall w0
    bus = StandinBus()
    out = tmp_path / "rec.npy.positions.csv"
    rec = rospositions.PositionsRecorder(bus, RosConfig(domain_id=0), "/odom", out, anchor, kind="odometry",
                                         codec=codec, wall_ns=lambda: now[0], log=lambda e, **f: lines.append((e, f)))
    key = f"0/odom/{ODOM_DDS}/{codec.type_hash('nav_msgs/msg/Odometry')}"
    assert bus.key == f"0/odom/{ODOM_DDS}/*"

    def send(data: bytes, k: str = key) -> None:
        bus.cb(Received(key=k, payload=data, encoding="", kind="put"))

    now[0] = w0 + 600_000_000
    send(odometry_cdr(codec, w0 + 500_000_000, 1.0, 2.0))  # 2.5 s device time, arrived 0.1 s later
    for junk in (b"", b"\x00\x01\x00\x00garbage", bytes(range(256)), odometry_cdr(codec, w0, 0, 0)[:30]):
        send(junk)
    send(odometry_cdr(codec, 0, 3.0, 4.0))  # unstamped: arrival time (2.6 s)
    send(odometry_cdr(codec, w0 - 3_000_000_000, 5.0, 6.0))  # before the device's time 0
    send(odometry_cdr(codec, w0 + 3_600 * 10**9, 7.0, 8.0))  # an hour off this host's clock
    send(pose_cdr(codec, w0, 9.0, 9.0), f"0/odom/geometry_msgs::msg::dds_::PoseStamped_/{'x' * 8}")
    now[0] = w0 + 1_000_000_000
    send(odometry_cdr(codec, w0 + 900_000_000, -1.25, 0.5))
    s = rec.close()
    assert bus.undeclared
    assert out.read_text() == "t,x,y\n2.500000,1.0000,2.0000\n2.600000,3.0000,4.0000\n2.900000,-1.2500,0.5000\n"
    assert {k: s[k] for k in ("written", "undecodable", "unstamped", "before_start", "off_clock", "other_type",
                              "dropped", "received")} == \
        dict(written=3, undecodable=4, unstamped=1, before_start=1, off_clock=1, other_type=1, dropped=3, received=10)
    assert s["rows"] == 3 and s["types"] == ["nav_msgs/msg/Odometry"] and s["header"] == "t,x,y"
    # one log line per kind of problem, however many samples had it
    assert sum("not the message" in e for e, _ in lines) == 1 and len(lines) == 5
    track = route.parse_positions(out.read_text())
    assert list(track.t) == [2_500_000, 2_600_000, 2_900_000]


def test_recorder_appends_under_the_same_header_and_refuses_another(codec, tmp_path):
    anchor = rospositions.LiveClock()
    w0 = 1_700_000_000_000_000_000
    anchor.observe(w0, 0)
    out = tmp_path / "p.csv"
    out.write_text("t,x,y\n0.100000,1.0000,1.0000\n")
    bus = StandinBus()
    rec = rospositions.PositionsRecorder(bus, RosConfig(domain_id=0), "/fix", out, anchor, append=True, codec=codec,
                                         wall_ns=lambda: w0 + 10**9, log=lambda *a, **k: None)
    bus.cb(Received(key=f"0/fix/{FIX_DDS}/h", payload=navsatfix_cdr(codec, w0 + 10**9, 1.0, 2.0), encoding="",
                    kind="put"))
    s = rec.close()
    assert out.read_text() == "t,x,y\n0.100000,1.0000,1.0000\n" and s["other_type"] == 1 and s["rows"] == 0


# --- live: lensd record with a ROS 2 publisher on loopback zenoh ----------------------------------


@pytest.fixture
def robot() -> Iterator[tuple[Bus, str]]:
    """The peer standing for the ROS graph's router: it listens, lensd record connects."""
    bus, ep = listening_peer("ros")
    try:
        yield bus, ep
    finally:
        bus.close()


def _source(tmp_path: Path, seconds: float) -> tuple[Path, np.ndarray]:
    rng = np.random.default_rng(3)
    n = 30_000
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, int(seconds * 1e6), n))
    ev["x"], ev["y"], ev["p"] = rng.integers(0, 128, n), rng.integers(0, 128, n), rng.integers(0, 2, n)
    src = tmp_path / "src.npz"
    write_events_npz(src, ev)
    return src, ev


def _record_while_publishing(bus: Bus, ep: str, tmp_path: Path, key: str, make, topic: str, extra: list[str],
                             garbage_every: int = 0) -> tuple[Path, dict, list[tuple[int, int]], np.ndarray, int]:
    """``lensd record`` (sim device, speed 2, a 3 s source) while a thread publishes
    ``make(stamp_ns, i)`` on ``key`` every 20 ms; returns the recording, its sidecar, the
    (i, stamp) pairs sent and the source events."""
    (tmp_path / "ros.toml").write_text("[ros]\ndomain_id = 7\nnamespace = \"/bot1\"\n")
    src, ev = _source(tmp_path, 3.0)
    out = tmp_path / "rec.npy"
    pub = bus.session.declare_publisher(key)
    sent: list[tuple[int, int]] = []
    stop = threading.Event()

    def publish() -> None:
        i = 0
        while not stop.is_set():
            stamp = time.time_ns()
            if garbage_every and i % garbage_every == garbage_every - 1:
                pub.put(b"\x00\x01\x00\x00" + bytes(range(40)))
            else:
                pub.put(make(stamp, i))
                sent.append((i, stamp))
            i += 1
            stop.wait(0.02)

    th = threading.Thread(target=publish, daemon=True)
    t_start = time.time_ns()
    th.start()
    try:
        rc = cli.main(["record", "--config", str(tmp_path / "ros.toml"), "--device", "sim", "--source", "events",
                       "--source-path", str(src), "--speed", "2", "--out", str(out), "--positions-topic", topic,
                       "--connect", ep, *extra])
    finally:
        stop.set()
        th.join()
        pub.undeclare()
    assert rc == 0
    meta = json.loads((tmp_path / "rec.npy.json").read_text())
    return out, meta, sent, ev, t_start


def _check_anchor(meta: dict, t_start: int) -> tuple[int, int, float, float]:
    """The sidecar's anchor: the rate the clock kept (2, --speed, on a host that keeps up;
    less on one that does not: the software Speck's clock follows its replay), and the
    device's time 0 lies after the command started. Returns it and the tolerance, µs, of a
    position against it: 5 ms, plus how far the live clock's pairs can part from one rate
    over the 3 s recording when the host did not keep up."""
    w0, d0, rate = int(round(meta["wall_time_s"] * 1e9)), meta["device_t_us_at_wall_time"], meta["device_rate"]
    assert 0.0 < rate <= 2.0 * 1.01
    zero_wall = w0 - d0 * 1000 / rate
    assert t_start <= zero_wall <= w0
    return w0, d0, rate, 5000.0 + abs(rate / 2.0 - 1.0) * 3.0e6


def test_record_writes_odometry_beside_the_events_on_the_device_clock(robot, codec, tmp_path, capsys):
    bus, ep = robot
    key = f"7/bot1/odom/{ODOM_DDS}/{codec.type_hash('nav_msgs/msg/Odometry')}"
    out, meta, sent, ev, t_start = _record_while_publishing(
        bus, ep, tmp_path, key, lambda s, i: odometry_cdr(codec, s, float(i), -0.5 * i), "odom",
        ["--positions-type", "odometry"], garbage_every=7)
    assert np.array_equal(np.load(out), ev)  # garbage on the topic did not touch the recording
    said = capsys.readouterr()
    p = meta["positions"]
    assert p["key"] == f"7/bot1/odom/{ODOM_DDS}/*" and p["file"] == "rec.npy.positions.csv"
    assert p["undecodable"] >= 1 and p["rows"] == p["written"] >= 10
    assert "positions: " in said.out and f"{p['undecodable']} undecodable" in said.out
    w0, d0, rate, tol = _check_anchor(meta, t_start)
    rows = np.loadtxt(tmp_path / "rec.npy.positions.csv", delimiter=",", skiprows=1)
    stamps = dict(sent)
    for t_s, x, y in rows:
        i = int(x)
        assert x == i and y == -0.5 * i
        expected_us = d0 + rate * (stamps[i] - w0) / 1000
        assert abs(t_s * 1e6 - expected_us) < tol  # within 5 ms of device time (anchor refreshed per read)
    assert rows[-1, 0] <= 3.0 + 0.5  # on the device clock: within the 3 s recording
    assert np.all(np.diff(rows[:, 0]) > 0)


def test_record_writes_gps_fixes_and_skips_those_without_a_fix(robot, codec, tmp_path):
    bus, ep = robot
    key = f"7/gps/fix/{FIX_DDS}/{codec.type_hash('sensor_msgs/msg/NavSatFix')}"
    make = lambda s, i: navsatfix_cdr(codec, s, -27.0 + 1e-5 * i, 153.0, status=-1 if i % 5 == 4 else 0)  # noqa: E731
    out, meta, sent, _ev, t_start = _record_while_publishing(bus, ep, tmp_path, key, make, "/gps/fix", [])
    p = meta["positions"]
    assert p["types"] == ["sensor_msgs/msg/NavSatFix"] and p["header"] == "t,lat,lon"  # type from the key
    assert p["no_fix"] >= 1 and p["rows"] >= 10
    w0, d0, rate, tol = _check_anchor(meta, t_start)
    text = (tmp_path / "rec.npy.positions.csv").read_text()
    assert text.startswith("t,lat,lon\n")
    stamps = dict(sent)
    for line in text.splitlines()[1:]:
        t_s, lat, lon = map(float, line.split(","))
        i = round((lat + 27.0) / 1e-5)
        assert i % 5 != 4 and abs(lat - (-27.0 + 1e-5 * i)) < 1e-9 and lon == 153.0
        assert abs(t_s * 1e6 - (d0 + rate * (stamps[i] - w0) / 1000)) < tol
    track = route.parse_positions(text)  # projected to metres about the first fix
    assert track.xy[0].tolist() == [0.0, 0.0] and track.xy[-1, 1] > 0


def test_a_new_recording_removes_an_earlier_ones_positions(tmp_path, capsys):
    src, _ = _source(tmp_path, 1.0)
    out = tmp_path / "rec.npy"
    stale = rospositions.beside_path(out)
    stale.write_text("t,x,y\n0,0,0\n1,1,1\n")
    assert cli.main(["record", "--device", "sim", "--source", "events", "--source-path", str(src), "--speed", "50",
                     "--out", str(out)]) == 0
    assert not stale.exists() and "earlier recording's positions" in capsys.readouterr().err


# --- train / eval --events find the CSV beside the recording -----------------------------------


def test_train_and_eval_events_pick_up_the_positions_beside_the_recording(tmp_path, capsys):
    pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=20.0))
    paths = {}
    for name, trav in (("reference", pair.reference), ("query", pair.query)):
        paths[name] = tmp_path / f"{name}.npy"
        with EventRecorder(paths[name]) as rec:
            for i in range(0, len(trav.events), 200_000):
                rec.append(trav.events[i : i + 200_000])
        rospositions.beside_path(paths[name]).write_text(synth.positions_csv(trav))
    out = tmp_path / "dist.lensmap"
    # distance places need positions: they come from beside the recording
    assert cli.main(["train", "--events", str(paths["reference"]), "--place-every-m", "4", "--sequence-length", "3",
                     "--out", str(out), "--quiet"]) == 0
    said = capsys.readouterr()
    assert f"positions: {rospositions.beside_path(paths['reference'])} (beside the recording)" in said.err
    m = mapfile.load(out)
    assert m.training["places_from"] == {"kind": "distance", "spacing": 4.0}
    assert all(p.position is not None for p in m.places)
    assert cli.main(["eval", "--map", str(out), "--events", str(paths["query"]), "--tolerance-m", "8", "--json"]) == 0
    said = capsys.readouterr()
    res = json.loads(said.out.strip().splitlines()[-1])  # stdout stays the JSON alone
    assert res["ground_truth"] == "positions" and "beside the recording" in said.err
    # without the CSV beside it, eval says it needs positions
    rospositions.beside_path(paths["query"]).unlink()
    assert cli.main(["eval", "--map", str(out), "--events", str(paths["query"])]) == 2
    assert "--positions" in capsys.readouterr().err


# --- the daemon's teach records positions too -------------------------------------------------


def test_a_daemon_teach_records_positions_and_builds_with_them(codec, tmp_path, teach_route):
    shutil.copy(teach_route[0] / "a.lensmap", tmp_path / "a.lensmap")
    shutil.copy(teach_route[0] / "query.npz", tmp_path / "query.npz")
    extra = teach_extra(tmp_path, "[ros]\ndomain_id = 5\n")
    # The software chip at --speed 10 needs a host that runs it 10x faster than real time;
    # one that cannot (aarch64 under emulation: ~1-4x) holds the device clock back to what
    # it has replayed, and the positions must follow that clock, not the nominal one.
    speed = 10.0
    p, port, maps = start_daemon(tmp_path, tmp_path, extra=extra, speed=speed)
    stop_pub = threading.Event()
    try:
        with connect_when_up(port) as bus:
            c = Collector(bus, "lensd/r1/**")
            assert c.wait(lambda g: any(k.endswith("/place") for k, _ in g))
            assert "positions_type" in teach(bus, "start", positions_topic="/odom", positions_type="gps")
            pub = bus.session.declare_publisher(f"5/odom/{ODOM_DDS}/{codec.type_hash('nav_msgs/msg/Odometry')}")

            t0 = time.time_ns()

            def publish() -> None:  # x: the wall seconds since t0, 20 Hz
                while not stop_pub.is_set():
                    now = time.time_ns()
                    pub.put(odometry_cdr(codec, now, (now - t0) / 1e9, 0.0))
                    stop_pub.wait(0.02)

            th = threading.Thread(target=publish, daemon=True)
            th.start()
            started_us = places(c.got)[-1]["bin_end_us"]
            started = teach(bus, "start", positions_topic="/odom", name="with-pos")
            assert started["state"] == "recording" and started["positions"] == 0
            assert c.wait(lambda g: teach(bus, "status")["seconds"] >= 12.0, timeout=30)
            stopped = teach(bus, "stop")
            taught = [m for m in places(c.got) if m["bin_end_us"] > started_us]
            assert stopped["state"] == "building" and stopped["positions"] >= 10
            assert c.wait(lambda g: any(m["event"] in ("teach_built", "teach_failed") for m in map_events(g)), timeout=60)
            done = [m for m in map_events(c.got) if m["event"] in ("teach_built", "teach_failed")][0]
            assert done["event"] == "teach_built", done.get("reason")
            stop_pub.set()
            th.join()
            pub.undeclare()
    finally:
        stop_pub.set()
        rc, _, out = stop(p)
    assert rc == 0, out
    m = mapfile.load(maps / "with-pos.lensmap")
    assert all(pl.position is not None for pl in m.places)  # built with the recorded positions
    (csv,) = (tmp_path / "teach").glob("*.npy.positions.csv")
    track = route.parse_positions(csv.read_text())
    # on the device clock: each position's device time is where the replay was at its wall
    # stamp (the place messages' bin ends against their publication), to within the bin the
    # software Speck's clock may lead its replay by and a read's worth of bins published at
    # once (max_read_us, 2 s) — the median: a stall of the daemon's loop between two clock
    # pairs puts a few positions further out. Measured: 1.3 s at --speed 150 on x86, 2.1 s
    # under emulation; the nominal clock drifted seconds further every second on a host too
    # slow for --speed (31 s to 87 s at --speed 150 on x86)
    wall = t0 / 1e9 + track.xy[:, 0]
    stamps, ends = [m["stamp"] for m in taught], [m["bin_end_us"] for m in taught]
    inside = (wall >= stamps[0]) & (wall <= stamps[-1])
    assert inside.sum() >= 10
    lead_s = (track.t[inside] - np.interp(wall[inside], stamps, ends)) / 1e6
    assert np.median(np.abs(lead_s)) < 1.0 + 2.0, lead_s
    slope = np.polyfit(track.t / 1e6, track.xy[:, 0], 1)[0]  # wall s per device s: 1 / the rate sustained
    assert slope > 0.95 / speed  # never faster than --speed
