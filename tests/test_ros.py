"""ROS 2 output: formats against the documented wire formats, CDR through rosbags, and a
live round trip on loopback zenoh (explicit tcp/127.0.0.1 endpoints, scouting off).

The expected keys and tokens below are written out by hand from the formats in
docs/protocol.md ("ROS 2"), which cite rmw_zenoh's liveliness_utils.cpp /
rmw_publisher_data.cpp and zenoh-plugin-ros2dds; they are not produced by lensd.ros.
No ROS 2 graph takes part: what a real rmw_zenoh node does with these bytes is not tested.
"""
from __future__ import annotations

import argparse
import io
import json
import math
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from helpers import wait_until
from zenoh.ext import Int64, UInt8, z_deserialize

from lensd.bus import protocol as P
from lensd.config import ConfigError, RosConfig, load_config
from lensd.errors import missing_package
from lensd.ros import formats as ros

JAZZY_POSE_HASH = "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"  # the reference's
POSE_DDS = "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"
DIAG_DDS = "diagnostic_msgs::msg::dds_::DiagnosticArray_"


@pytest.fixture(scope="module")
def codecs() -> dict[str, ros.Codec]:
    return {d: ros.Codec(ros.load_typestore(d), d) for d in ros.DISTROS}


def status(state: str = "running", **kw: Any) -> dict[str, Any]:
    body = dict(
        state=state,
        device={"backend": "sim", "name": "synthetic", "detail": "seed 0"},
        map=P.map_summary(map_id="m1", places=5, shape=(9, 12, 5), source="demo"),
        rates={"bins_per_s": 1.0, "input_events_per_s": 1000.0, "output_spikes_per_s": 40.0},
        counters={"bins": 3, "estimates": 2, "no_estimates": 1, "maps_loaded": 1, "maps_rejected": 0, "errors": 0},
        last_error=None, uptime_s=3.5, version="0.1.0",
    )
    body.update(kw)
    return P.status_body(**body)


# --- type hashes and keys ---------------------------------------------------------------------


def test_type_hash_per_distro(codecs):
    # rosbags computes the hash the reference quotes; Humble's rmw_zenoh writes a literal instead
    assert codecs["jazzy"].rihs01(ros.POSE_TYPE) == JAZZY_POSE_HASH
    assert codecs["jazzy"].type_hash(ros.POSE_TYPE) == JAZZY_POSE_HASH
    assert codecs["kilted"].type_hash(ros.POSE_TYPE) == JAZZY_POSE_HASH  # the message did not change
    assert codecs["humble"].type_hash(ros.POSE_TYPE) == "TypeHashNotSupported"
    assert codecs["humble"].type_hash(ros.DIAGNOSTICS_TYPE) == "TypeHashNotSupported"
    diag = codecs["jazzy"].type_hash(ros.DIAGNOSTICS_TYPE)
    assert diag.startswith("RIHS01_") and len(diag) == 7 + 64 and diag != JAZZY_POSE_HASH


@pytest.mark.parametrize("distro", ros.DISTROS)
@pytest.mark.parametrize("namespace, domain, pose_part", [("", 0, "lensd/pose"), ("/bot1", 7, "bot1/lensd/pose"),
                                                          ("/fleet/bot_2", 232, "fleet/bot_2/lensd/pose")])
def test_rmw_zenoh_keys_exactly(codecs, distro, namespace, domain, pose_part):
    c = codecs[distro]
    pose_hash = "TypeHashNotSupported" if distro == "humble" else JAZZY_POSE_HASH
    diag_hash = c.type_hash(ros.DIAGNOSTICS_TYPE)
    pl = ros.plan(RosConfig(enabled=True, distro=distro, domain_id=domain, namespace=namespace), c, "ab12", env={})
    assert pl.pose.key == f"{domain}/{pose_part}/{POSE_DDS}/{pose_hash}"
    assert pl.pose.topic == "/" + pose_part
    # /diagnostics is absolute: not under the namespace
    assert pl.diagnostics.key == f"{domain}/diagnostics/{DIAG_DDS}/{diag_hash}"
    for key in (pl.pose.key, pl.diagnostics.key):
        zenoh.KeyExpr(key)  # a valid zenoh key (zenoh raises otherwise)


@pytest.mark.parametrize("namespace, pose_key, diag_key", [("", "lensd/pose", "diagnostics"),
                                                           ("/bot1", "bot1/lensd/pose", "bot1/diagnostics")])
def test_bridge_keys_exactly(codecs, namespace, pose_key, diag_key):
    pl = ros.plan(RosConfig(flavour="bridge", namespace=namespace), codecs["jazzy"], "ab12", env={})
    assert (pl.pose.key, pl.diagnostics.key) == (pose_key, diag_key)
    assert pl.pose.topic == "/lensd/pose" and pl.domain_id is None
    assert pl.node_token is None and pl.pose.token is None and pl.pose.gid is None  # no graph tokens, no attachment


def test_topic_resolution_and_names():
    assert ros.resolve_topic("lensd/pose", "/bot1", "lensd") == "/bot1/lensd/pose"
    assert ros.resolve_topic("lensd/pose", "", "lensd") == "/lensd/pose"
    assert ros.resolve_topic("/diagnostics", "/bot1", "lensd") == "/diagnostics"
    assert ros.resolve_topic("~/pose", "/bot1", "vpr") == "/bot1/vpr/pose"
    for bad in ("", "/", "lensd//pose", "lensd/pose/", "1pose", "lensd/pose*", "a b"):
        assert ros.topic_problem(bad), bad
    for bad in ("bot1", "/bot1/", "//", "/1bot"):
        assert ros.namespace_problem(bad), bad
    with pytest.raises(ros.RosError):
        ros.resolve_topic("lensd/pose", "bot1", "lensd")


def test_domain_id_from_config_or_environment():
    assert ros.resolve_domain_id(5, {"ROS_DOMAIN_ID": "9"}) == 5
    assert ros.resolve_domain_id(-1, {"ROS_DOMAIN_ID": "9"}) == 9
    assert ros.resolve_domain_id(-1, {}) == 0
    for bad in ("x", "-3", "233"):
        with pytest.raises(ros.RosError, match="ROS_DOMAIN_ID"):
            ros.resolve_domain_id(-1, {"ROS_DOMAIN_ID": bad})


@pytest.mark.parametrize("key, value", [("ros.flavour", "dds"), ("ros.distro", "iron"), ("ros.domain_id", 233),
                                        ("ros.namespace", "bot1"), ("ros.topic", "lensd//pose"),
                                        ("ros.node_name", "my-node"), ("ros.frame_id", "/map")])
def test_bad_ros_config_is_refused_naming_the_key(key, value):
    with pytest.raises(ConfigError) as ei:
        load_config(None, {key: value})
    assert ei.value.key == key


def test_ros_defaults():
    r = load_config(None).ros
    assert (r.enabled, r.flavour, r.distro, r.domain_id, r.topic, r.frame_id) == (False, "rmw_zenoh", "jazzy", -1, "lensd/pose", "map")


# --- attachment and liveliness tokens -------------------------------------------------------------


def test_attachment_is_33_bytes_that_zenoh_ext_decodes():
    gid = bytes(range(100, 116))
    data = ros.attachment(42, 1_700_000_000_123_456_789, gid)
    assert len(data) == ros.ATTACHMENT_BYTES == 33
    assert data[16] == 0x10  # the sequence length prefix of the GID
    seq, ts, g = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(data))
    assert (seq, ts, g) == (42, 1_700_000_000_123_456_789, gid)
    # the GID as a sequence of 16 uint8, the way rmw_zenoh reads it
    assert z_deserialize(tuple[Int64, Int64, list[UInt8]], zenoh.ZBytes(data))[2] == list(gid)
    assert ros.parse_attachment(data) == (42, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ros.RosError):
        ros.attachment(1, 0, b"short")
    with pytest.raises(ros.RosError):
        ros.parse_attachment(data[:-1])


def test_qos_field():
    assert ros.qos_field() == "::,10:,:,:,,"  # keep-last 10, reliable, volatile
    assert ros.qos_field(depth=42) == "::,:,:,:,,"  # all rmw_zenoh defaults
    assert ros.qos_field(ros.RELIABILITY_BEST_EFFORT, ros.DURABILITY_TRANSIENT_LOCAL, depth=1) == "2:1:,1:,:,:,,"


def test_liveliness_tokens_for_a_namespaced_robot(codecs):
    zid = "1f2e3d4c5b6a79880123456789abcdef"
    pl = ros.plan(RosConfig(enabled=True, distro="jazzy", domain_id=3, namespace="/fleet/bot1"), codecs["jazzy"], zid, env={})
    assert pl.node_token == f"@ros2_lv/3/{zid}/0/0/NN/%/%fleet%bot1/lensd"
    assert pl.pose.token == (f"@ros2_lv/3/{zid}/0/1/MP/%/%fleet%bot1/lensd/%fleet%bot1%lensd%pose/"
                             f"{POSE_DDS}/{JAZZY_POSE_HASH}/::,10:,:,:,,")
    diag_hash = codecs["jazzy"].type_hash(ros.DIAGNOSTICS_TYPE)
    assert pl.diagnostics.token == f"@ros2_lv/3/{zid}/0/2/MP/%/%fleet%bot1/lensd/%diagnostics/{DIAG_DDS}/{diag_hash}/::,10:,:,:,,"
    # at the root the namespace field is "%"; on Humble the hash field is the literal
    root = ros.plan(RosConfig(enabled=True, distro="humble", domain_id=0), codecs["humble"], zid, env={})
    assert root.node_token == f"@ros2_lv/0/{zid}/0/0/NN/%/%/lensd"
    assert root.pose.token.endswith(f"/%/%/lensd/%lensd%pose/{POSE_DDS}/TypeHashNotSupported/::,10:,:,:,,")
    for tok in (pl.node_token, pl.pose.token, root.pose.token):
        assert all(tok.split("/")), tok  # rmw_zenoh refuses a token with an empty chunk
        zenoh.KeyExpr(tok)
    assert pl.pose.gid != pl.diagnostics.gid and len(pl.pose.gid) == 16


# --- the pose -----------------------------------------------------------------------------------------


def _yaw(q) -> float:
    return 2.0 * math.atan2(q[2], q[3])


def test_pose_fields_from_the_documented_input():
    stamp = 1_700_000_000_250_000_000
    p = ros.PoseInput("tracking", stamp, x=3.0, y=-4.0, cov_xy=[[0.5, 0.1], [0.1, 0.8]], heading=2.5, heading_var=0.09)
    f = ros.pose_fields(p)
    assert f["position"] == (3.0, -4.0, 0.0)
    assert math.isclose(_yaw(f["orientation"]), 2.5) and f["orientation"][:2] == (0.0, 0.0)
    assert math.isclose(sum(v * v for v in f["orientation"]), 1.0)
    cov = np.array(f["covariance"]).reshape(6, 6)
    assert cov[0, 0] == 0.5 and cov[1, 1] == 0.8 and cov[0, 1] == cov[1, 0] == 0.1 and cov[5, 5] == 0.09
    assert cov[2, 2] == cov[3, 3] == cov[4, 4] == 0.0  # planar: z, roll, pitch known to be 0
    assert f["stamp"] == (1_700_000_000, 250_000_000)
    # nothing at all while lost
    assert ros.pose_fields(ros.PoseInput("lost", stamp, x=3.0, y=-4.0)) is None
    # heading unknown: yaw variance says so
    f2 = ros.pose_fields(ros.PoseInput("initialising", stamp, x=1.0, y=1.0, along_var=4.0))
    c2 = np.array(f2["covariance"]).reshape(6, 6)
    assert c2[5, 5] == ros.UNKNOWN_VARIANCE and c2[0, 0] == c2[1, 1] == 4.0
    # no positions in the map: a 1-D route frame
    f3 = ros.pose_fields(ros.PoseInput("tracking", stamp, along=42.3, along_var=0.7))
    assert f3["position"] == (42.3, 0.0, 0.0) and f3["covariance"][0] == 0.7 and f3["covariance"][7] == 0.0
    with pytest.raises(ros.RosError):
        ros.pose_fields(ros.PoseInput("tracking", stamp, x=float("nan"), y=0.0))


def test_pose_input_from_a_lensd_pose_message():
    body = P.pose_body(status="tracking", position=(1.0, 2.0), velocity=(0.0, -1.0),
                       covariance=[0.3, 0.0, 0.1, 0.0, 0.0, 0.4, 0.0, 0.2, 0.1, 0.0, 1.0, 0.0, 0.0, 0.2, 0.0, 1.0],
                       place=12.5, map_id="m1")
    p = ros.PoseInput.from_pose_body(body, 10**18)
    assert (p.x, p.y, p.along, p.state) == (1.0, 2.0, 12.5, "tracking")
    assert list(p.cov_xy) == [0.3, 0.0, 0.0, 0.4]  # the (x, y) block of the 4x4
    assert math.isclose(p.heading, -math.pi / 2)  # no heading field: the direction of travel
    q = ros.PoseInput.from_pose_body(dict(body, heading=0.25, heading_var=0.01, covariance=[1.0, 0.0, 0.0, 2.0]), 0)
    assert (q.heading, q.heading_var, list(q.cov_xy)) == (0.25, 0.01, [1.0, 0.0, 0.0, 2.0])


def test_ros_time_is_exact_in_nanoseconds():
    assert ros.ros_time(1_700_000_000_999_999_999) == (1_700_000_000, 999_999_999)
    assert ros.wall_ns_from_seconds(1.5) == 1_500_000_000
    with pytest.raises(ros.RosError):
        ros.ros_time(-1)


# --- CDR round trips -------------------------------------------------------------------------------------


@pytest.mark.parametrize("distro", ros.DISTROS)
def test_pose_cdr_round_trip(codecs, distro):
    c = codecs[distro]
    f = ros.pose_fields(ros.PoseInput("tracking", 1_700_000_001_000_000_123, x=12.4, y=-3.1,
                                      cov_xy=[0.25, 0.02, 0.02, 0.3], heading=-1.0, heading_var=0.05))
    data = c.pose_cdr(f, "map")
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    m = c.decode(data, ros.POSE_TYPE)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (1_700_000_001, 123, "map")
    pp = m.pose.pose
    assert (pp.position.x, pp.position.y, pp.position.z) == (12.4, -3.1, 0.0)
    assert math.isclose(_yaw((pp.orientation.x, pp.orientation.y, pp.orientation.z, pp.orientation.w)), -1.0)
    assert m.pose.covariance.tolist() == f["covariance"]


@pytest.mark.parametrize("distro", ros.DISTROS)
def test_diagnostics_cdr_round_trip(codecs, distro):
    c = codecs[distro]
    st = status(last_error="device lost: unplugged")
    level, message = ros.diagnostic_level(st)
    data = c.diagnostics_cdr((1_700_000_000, 5), level, "lensd: place recognition", message, "r1/sim:synthetic",
                             ros.diagnostic_values(st))
    assert data[:4] == b"\x00\x01\x00\x00"
    m = c.decode(data, ros.DIAGNOSTICS_TYPE)
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1_700_000_000, 5)
    (s,) = m.status
    assert (s.level, s.name, s.message, s.hardware_id) == (ros.LEVEL_ERROR, "lensd: place recognition",
                                                          "device lost: unplugged", "r1/sim:synthetic")
    kv = {v.key: v.value for v in s.values}
    assert kv["state"] == "running" and kv["map_id"] == "m1" and kv["bins"] == "3" and kv["errors"] == "0"
    assert kv["device_backend"] == "sim" and kv["last_error"] == "device lost: unplugged"
    with pytest.raises(ros.RosError):
        c.decode(data[:20], ros.DIAGNOSTICS_TYPE)


@pytest.mark.parametrize("distro", ros.DISTROS)
def test_diagnostics_name_the_atlas_segment_in_use(codecs, distro):
    """The pose message has no field for it: on an atlas the diagnostics say which segment the
    chip holds (published at each status, and the daemon sends one at each swap)."""
    c = codecs[distro]
    atlas_map = P.map_summary(map_id="seg2", places=200, shape=(100, 400, 200), source="demo", atlas_id="a1",
                              segment=2, segments=5, segment_first=356, atlas_places=980)
    st = status(map=atlas_map)
    data = c.diagnostics_cdr((1, 0), ros.LEVEL_OK, "lensd", "ok", "r1/sim", ros.diagnostic_values(st))
    kv = {v.key: v.value for v in c.decode(data, ros.DIAGNOSTICS_TYPE).status[0].values}
    assert (kv["atlas_id"], kv["segment"], kv["segments"], kv["segment_first"], kv["atlas_places"]) == (
        "a1", "2", "5", "356", "980")
    assert kv["map_id"] == "seg2"
    assert "segment" not in dict(ros.diagnostic_values(status()))  # a plain map: no atlas keys


def test_diagnostic_levels_from_the_state():
    assert ros.diagnostic_level(status())[0] == ros.LEVEL_OK
    for state in ("starting", "reloading", "stopping"):
        assert ros.diagnostic_level(status(state))[0] == ros.LEVEL_WARN
    assert ros.diagnostic_level(status(map=None)) == (ros.LEVEL_ERROR, "running without a map")
    assert ros.diagnostic_level(status(last_error="device lost: x"))[0] == ros.LEVEL_ERROR
    assert ros.diagnostic_level(status(last_error="device was lost (x); reopened"))[0] == ros.LEVEL_OK
    more = status(counters={"bins": 9, "estimates": 2, "no_estimates": 1, "maps_loaded": 1, "maps_rejected": 1, "errors": 2},
                  last_error="map rejected (x): bad")
    assert ros.diagnostic_level(more, previous_errors=0)[0] == ros.LEVEL_WARN
    assert ros.diagnostic_level(more, previous_errors=2)[0] == ros.LEVEL_OK


# --- without rosbags ---------------------------------------------------------------------------------------


def test_without_rosbags_the_output_is_off_and_says_why():
    def absent(distro: str):
        raise missing_package("the ROS 2 output", "rosbags", "ros")

    pub, entry = ros.open_output(object(), RosConfig(enabled=True), "r1", loader=absent)
    assert pub is None and entry["enabled"] is False
    assert "rosbags" in entry["reason"] and "lensd[ros]" in entry["reason"]
    pub, entry = ros.open_output(object(), RosConfig(enabled=False), "r1", loader=absent)
    assert pub is None and entry == {"enabled": False, "reason": None}


# --- live, on loopback zenoh ---------------------------------------------------------------------------------


def test_live_rmw_zenoh_samples_carry_attachments_and_decode(pair, codecs):
    robot, other, _ep = pair
    cfg = RosConfig(enabled=True, distro="jazzy", domain_id=4, namespace="/bot1")
    pub = ros.RosPublisher(robot, cfg, "r1", codec=codecs["jazzy"], env={})
    got: list[tuple[str, bytes, bytes | None]] = []

    def on_sample(s: zenoh.Sample) -> None:
        got.append((str(s.key_expr), s.payload.to_bytes(), None if s.attachment is None else s.attachment.to_bytes()))

    key = f"4/bot1/lensd/pose/{POSE_DDS}/{JAZZY_POSE_HASH}"
    assert pub.plan.pose.key == key
    subs = [other.session.declare_subscriber(key, on_sample),
            other.session.declare_subscriber(pub.plan.diagnostics.key, on_sample)]
    try:
        assert wait_until(lambda: pub._pub_pose.matching_status.matching)
        # the graph sees the node and both publishers
        tokens = {str(r.ok.key_expr) for r in other.session.liveliness().get("@ros2_lv/4/**", timeout=2.0) if r.ok}
        assert {pub.plan.node_token, pub.plan.pose.token, pub.plan.diagnostics.token} <= tokens
        t0 = time.time_ns()
        assert pub.publish_pose(ros.PoseInput("lost", t0, x=0.0, y=0.0)) is False  # nothing while lost
        for i in range(3):
            assert pub.publish_pose(ros.PoseInput("tracking", t0 + i, x=float(i), y=1.0, cov_xy=[1, 0, 0, 1], heading=0.1))
        assert pub.publish_diagnostics(status())
        assert wait_until(lambda: len(got) >= 4)
    finally:
        for s in subs:
            s.undeclare()
    poses = [g for g in got if g[0] == key]
    assert len(poses) == 3
    for i, (_k, payload, att) in enumerate(poses):
        seq, ts, gid = z_deserialize(tuple[Int64, Int64, bytes], zenoh.ZBytes(att))
        assert len(att) == 33 and seq == i + 1 and gid == pub.plan.pose.gid and ts >= t0
        m = codecs["jazzy"].decode(payload, ros.POSE_TYPE)
        assert m.pose.pose.position.x == float(i) and m.header.stamp.nanosec == (t0 + i) % 10**9
    (diag,) = [g for g in got if g[0] == pub.plan.diagnostics.key]
    assert ros.parse_attachment(diag[2])[0] == 1
    assert codecs["jazzy"].decode(diag[1], ros.DIAGNOSTICS_TYPE).status[0].level == ros.LEVEL_OK
    assert {k: pub.counters[k] for k in ("pose", "pose_skipped", "diagnostics", "errors")} == \
        {"pose": 3, "pose_skipped": 1, "diagnostics": 1, "errors": 0}
    # closing the bus withdraws the tokens
    pub.undeclare()
    assert wait_until(lambda: not [r for r in other.session.liveliness().get("@ros2_lv/4/**", timeout=1.0) if r.ok])


def test_live_bridge_keys_have_no_attachment_and_ros_echo_decodes(pair, codecs):
    from lensd.cli import ros_echo as rosecho

    robot, other, ep = pair
    cfg = RosConfig(enabled=True, flavour="bridge", namespace="/bot1")
    pub = ros.RosPublisher(robot, cfg, "r1", codec=codecs["jazzy"])
    got: list = []
    sub = other.session.declare_subscriber("bot1/lensd/pose", lambda s: got.append(s.attachment))
    try:
        assert wait_until(lambda: pub._pub_pose.matching_status.matching)
        pub.publish_pose(ros.PoseInput("tracking", time.time_ns(), x=1.0, y=2.0))
        assert wait_until(lambda: got) and got[0] is None
    finally:
        sub.undeclare()
    # lensd ros-echo, in-process, against the same publisher
    parser = argparse.ArgumentParser()
    rosecho.add_arguments(parser.add_subparsers())
    args = parser.parse_args(["ros-echo", "--connect", ep, "--flavour", "bridge", "--namespace", "/bot1",
                              "--json", "--count", "2", "--duration", "10"])
    out, err = io.StringIO(), io.StringIO()
    import threading

    stop = threading.Event()

    def keep_publishing() -> None:
        i = 0
        while not stop.is_set():
            pub.publish_pose(ros.PoseInput("tracking", time.time_ns(), x=float(i), y=2.0))
            pub.publish_diagnostics(status())
            i += 1
            stop.wait(0.1)

    t = threading.Thread(target=keep_publishing, daemon=True)
    t.start()
    try:
        rc = rosecho.echo_main(args, out, err)
    finally:
        stop.set()
        t.join()
    assert rc == 0, err.getvalue()
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    assert len(lines) == 2
    types = {x["type"] for x in lines}
    assert types <= {ros.POSE_TYPE, ros.DIAGNOSTICS_TYPE}
    for x in lines:
        assert x["attachment"] is None and x["key"] in ("bot1/lensd/pose", "bot1/diagnostics")
        if x["type"] == ros.POSE_TYPE:
            assert x["message"]["pose"]["pose"]["position"]["y"] == 2.0
        else:
            assert x["message"]["status"][0]["level"] == ros.LEVEL_OK


def test_ros_echo_says_when_the_distro_does_not_match(pair, codecs):
    """A Humble graph and a Jazzy echo: the samples are there under another hash; say so."""
    import threading

    from lensd.cli import ros_echo as rosecho

    robot, _other, ep = pair
    pub = ros.RosPublisher(robot, RosConfig(enabled=True, distro="humble", domain_id=0), "r1", codec=codecs["humble"], env={})
    parser = argparse.ArgumentParser()
    rosecho.add_arguments(parser.add_subparsers())
    stop = threading.Event()

    def keep_publishing() -> None:
        while not stop.is_set():
            pub.publish_pose(ros.PoseInput("tracking", time.time_ns(), x=1.0, y=2.0))
            stop.wait(0.05)

    t = threading.Thread(target=keep_publishing, daemon=True)
    t.start()
    try:
        out, err = io.StringIO(), io.StringIO()
        wrong = parser.parse_args(["ros-echo", "--connect", ep, "--distro", "jazzy", "--domain-id", "0",
                                   "--only", "pose", "--duration", "1.5"])
        assert rosecho.echo_main(wrong, out, err) == rosecho.EXIT_NOTHING
        assert "TypeHashNotSupported" in err.getvalue() and "ros.distro" in err.getvalue() and not out.getvalue()
        out, err = io.StringIO(), io.StringIO()
        right = parser.parse_args(["ros-echo", "--connect", ep, "--distro", "humble", "--domain-id", "0",
                                   "--only", "pose", "--count", "1", "--duration", "10"])
        assert rosecho.echo_main(right, out, err) == 0, err.getvalue()
        line = out.getvalue().strip()
        assert line.startswith("pose /lensd/pose seq ") and " x 1.000 y 2.000 " in line and "frame map" in line
    finally:
        stop.set()
        t.join()


def test_daemon_hook_without_rosbags_stays_off_and_the_status_says_why(pair):
    from lensd.daemon.rosout import RosOutput

    robot, other, _ep = pair

    def absent(distro: str):
        raise missing_package("the ROS 2 output", "rosbags", "ros")

    out = RosOutput(RosConfig(enabled=True), "r1", pose_source=lambda est: {"status": "tracking", "position": [1, 2]},
                    loader=absent)
    out.on_bus(robot)
    entry = out.status()
    assert entry["enabled"] is False and "pip install 'lensd[ros]'" in entry["reason"]
    out.on_estimate(None, None)  # nothing to publish with, nothing raised
    out.on_status(status())
    assert not [r for r in other.session.liveliness().get("@ros2_lv/**", timeout=1.0) if r.ok]
    out.close()


def test_status_text_for_lensd_status():
    from lensd.cli.watch import render_status

    off = ros.status_text({"enabled": False, "reason": "the ROS 2 output needs the optional package 'rosbags'"})
    assert off.startswith("off: ") and "rosbags" in off
    assert ros.status_text({"enabled": False, "reason": None}) == "off"
    on = {"enabled": True, "flavour": "rmw_zenoh", "distro": "humble", "domain_id": 3, "pose_topic": "/lensd/pose",
          "diagnostics_topic": "/diagnostics", "pose": 7, "pose_skipped": 2, "diagnostics": 4, "errors": 0,
          "pose_source": True}
    assert ros.status_text(on) == ("rmw_zenoh humble, domain 3, pose /lensd/pose 7 sent, 2 skipped (lost); "
                                   "/diagnostics 4 sent; errors 0")
    assert "none (no pose track)" in ros.status_text(dict(on, pose_source=False))
    lines = render_status(dict(status(), robot_id="r1", ros=on))
    assert lines[-1].startswith("ros 2      rmw_zenoh humble")


def test_pose_source_reads_the_track_output_of_the_same_bin_only():
    from types import SimpleNamespace

    from lensd.daemon.rosout import pose_source_from

    class Pose:
        def __init__(self, t):
            self.t = t

        def body(self):
            return {"status": "tracking", "position": [1.0, 2.0], "t": self.t}

    track = SimpleNamespace(name="track", last=None)
    outputs: list = [SimpleNamespace(name="other")]
    src = pose_source_from(outputs)
    est = SimpleNamespace(bin_end_us=5_000_000)
    assert src(est) is None  # no track output yet
    outputs.append(track)  # found at call time
    assert src(est) is None  # no pose yet
    track.last = Pose(4.0)
    assert src(est) is None  # the previous bin's pose: not published as this one's
    track.last = Pose(5.0)
    assert src(est) == {"status": "tracking", "position": [1.0, 2.0], "t": 5.0}


def test_a_bad_ros_domain_id_turns_the_output_off_with_the_reason(pair):
    robot, _other, _ep = pair
    pub, entry = ros.open_output(robot, RosConfig(enabled=True), "r1", env={"ROS_DOMAIN_ID": "seven"})
    assert pub is None and entry["enabled"] is False and "ROS_DOMAIN_ID='seven'" in entry["reason"]
    pub, entry = ros.open_output(robot, RosConfig(enabled=True, domain_id=5), "r1", env={"ROS_DOMAIN_ID": "seven"})
    assert pub is not None and entry["domain_id"] == 5  # the configured id wins over the environment
    pub.undeclare()
