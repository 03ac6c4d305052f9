"""The place topic (vision_msgs/msg/Classification) and /initialpose
(geometry_msgs/msg/PoseWithCovarianceStamped): formats by hand, CDR through rosbags, and
live on loopback zenoh (explicit tcp/127.0.0.1 endpoints, scouting off).

vision_msgs is not in rosbags' type stores: lensd registers its two types from their .msg
fields, and the RIHS01 hash is computed from those. That hash has not been compared with
one from a real vision_msgs install (none here).
"""
from __future__ import annotations

import argparse
import io
import json
import threading
import time

import numpy as np
import pytest
from helpers import wait_until

from lensd.bus import protocol as P
from lensd.config import ConfigError, RosConfig, load_config
from lensd.ros import formats as ros

POSE_HASH = "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"


@pytest.fixture(scope="module")
def codecs() -> dict[str, ros.Codec]:
    return {d: ros.Codec(ros.load_typestore(d), d) for d in ros.DISTROS}


def place(status="ok", top_k=((17, 0.9), (18, 0.7), (3, 0.2)), map_id="0123456789abcdef"):
    return P.place_body(bin=5, bin_start_us=4_000_000, bin_end_us=5_000_000, status=status,
                        place=top_k[0][0] if status == "ok" and top_k else None,
                        score=top_k[0][1] if status == "ok" and top_k else None, top_k=top_k if status == "ok" else (),
                        map_id=map_id)


def initialpose_cdr(codec: ros.Codec, x: float, y: float, yaw: float, cov=(0.25, 0.0, 0.0, 0.25), frame="map",
                    stamp_ns=1_700_000_000_123_000_000) -> bytes:
    fields = {"position": (x, y, 0.0), "orientation": (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)),
              "covariance": [cov[0], cov[1], 0, 0, 0, 0, cov[2], cov[3]] + [0.0] * 27 + [0.07],
              "stamp": ros.ros_time(stamp_ns)}
    return codec.pose_cdr(fields, frame)


# --- the message and its hash ------------------------------------------------------------------


def test_place_type_is_registered_with_a_rihs01_hash_on_every_distro(codecs):
    hashes = {d: c.rihs01(ros.PLACE_TYPE) for d, c in codecs.items()}
    assert all(h.startswith("RIHS01_") and len(h) == 7 + 64 for h in hashes.values())
    assert len(set(hashes.values())) == 1  # std_msgs/Header is the same on all three
    assert codecs["humble"].type_hash(ros.PLACE_TYPE) == "TypeHashNotSupported"
    ros.register_vision_msgs(codecs["jazzy"].ts)  # idempotent
    assert codecs["jazzy"].rihs01(ros.PLACE_TYPE) == hashes["jazzy"]
    # the hash is of the fields only: the same definition registered afresh gives the same
    fresh = ros.load_typestore("jazzy")
    assert str(fresh.hash_rihs01(ros.PLACE_TYPE)) == hashes["jazzy"]


@pytest.mark.parametrize("distro", ros.DISTROS)
def test_place_cdr_round_trip(codecs, distro):
    c = codecs[distro]
    hyps = ros.place_hypotheses(place())
    assert hyps == [("0123456789abcdef/17", 0.9), ("0123456789abcdef/18", 0.7), ("0123456789abcdef/3", 0.2)]
    data = c.place_cdr((12, 345), "map", hyps)
    assert data[:4] == b"\x00\x01\x00\x00"
    m = c.decode(data, ros.PLACE_TYPE)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (12, 345, "map")
    assert [(h.class_id, h.score) for h in m.results] == hyps
    assert ros.parse_class_id(m.results[0].class_id) == ("0123456789abcdef", 17)


def test_place_hypotheses_without_an_estimate_or_top_k():
    assert ros.place_hypotheses(place(status="no_estimate")) == []
    assert ros.place_hypotheses(place(status="warming_up")) == []
    one = P.place_body(bin=1, bin_start_us=0, bin_end_us=1, status="ok", place=4, score=2.5, map_id=None)
    assert ros.place_hypotheses(one) == [("none/4", 2.5)]
    with pytest.raises(ros.RosError):
        ros.parse_class_id("17")
    with pytest.raises(ros.RosError):
        ros.parse_class_id("abc/x")


def test_place_and_initialpose_keys_and_tokens(codecs):
    cfg = RosConfig(enabled=True, distro="jazzy", domain_id=3, namespace="/bot1")
    zid = "a" * 32
    plan = ros.plan(cfg, codecs["jazzy"], zid, env={})
    th = codecs["jazzy"].rihs01(ros.PLACE_TYPE)
    assert plan.place.topic == "/bot1/lensd/place"
    assert plan.place.key == f"3/bot1/lensd/place/vision_msgs::msg::dds_::Classification_/{th}"
    assert plan.place.token == (f"@ros2_lv/3/{zid}/0/3/MP/%/%bot1/lensd/%bot1%lensd%place/"
                                f"vision_msgs::msg::dds_::Classification_/{th}/::,10:,:,:,,")
    # the initial pose: relative, so /bot1/initialpose (Nav2's namespaced convention); a subscription
    assert plan.initialpose.topic == "/bot1/initialpose"
    assert plan.initialpose.key == f"3/bot1/initialpose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/{POSE_HASH}"
    assert plan.initialpose.token.split("/")[5] == "MS" and plan.initialpose.token.split("/")[4] == "4"
    assert plan.subscription_key(plan.initialpose) == \
        "3/bot1/initialpose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/*"
    # humble
    hplan = ros.plan(cfg, codecs["humble"], zid, env={})
    assert hplan.place.key.endswith("::Classification_/TypeHashNotSupported")
    # bridge: plain keys, no tokens
    bplan = ros.plan(RosConfig(enabled=True, flavour="bridge", namespace="/bot1"), codecs["jazzy"], zid)
    assert (bplan.place.key, bplan.initialpose.key, bplan.place.token) == ("bot1/lensd/place", "bot1/initialpose", None)
    assert bplan.subscription_key(bplan.initialpose) == "bot1/initialpose"
    # off
    off = ros.plan(RosConfig(enabled=True, place_topic="", initialpose_topic=""), codecs["jazzy"], zid, env={})
    assert off.place is None and off.initialpose is None


def test_config_accepts_empty_topics_and_rejects_bad_ones():
    assert load_config(None, {"ros.place_topic": ""}).ros.place_topic == ""
    with pytest.raises(ConfigError):
        load_config(None, {"ros.place_topic": "9bad"})
    with pytest.raises(ConfigError):
        load_config(None, {"ros.initialpose_max_m": -1.0})


def test_initial_pose_decodes_position_yaw_and_covariance(codecs):
    c = codecs["jazzy"]
    ip = ros.initial_pose(c.decode(initialpose_cdr(c, 3.0, -4.0, 0.5, cov=(0.3, 0.1, 0.1, 0.2)), ros.INITIALPOSE_TYPE))
    assert (ip.x, ip.y, ip.frame_id) == (3.0, -4.0, "map")
    assert ip.yaw == pytest.approx(0.5)
    assert ip.cov_xy == (0.3, 0.1, 0.1, 0.2) and ip.yaw_var == pytest.approx(0.07)
    assert ip.stamp_ns == 1_700_000_000_123_000_000
    bad = c.decode(initialpose_cdr(c, float("nan"), 0.0, 0.0), ros.INITIALPOSE_TYPE)
    with pytest.raises(ros.RosError):
        ros.initial_pose(bad)
    neg = c.decode(initialpose_cdr(c, 0.0, 0.0, 0.0, cov=(-1.0, 0, 0, 1)), ros.INITIALPOSE_TYPE)
    with pytest.raises(ros.RosError):
        ros.initial_pose(neg)


def test_status_text_names_place_and_initialpose():
    entry = {"enabled": True, "flavour": "rmw_zenoh", "distro": "jazzy", "domain_id": 0, "pose_topic": "/lensd/pose",
             "diagnostics_topic": "/diagnostics", "place_topic": "/lensd/place", "place": 7,
             "initialpose_topic": "/initialpose", "initialpose": 2, "initialpose_refused": 1}
    text = ros.status_text(entry)
    assert "place /lensd/place 7 sent" in text and "/initialpose 2 received, 1 refused" in text


# --- live ---------------------------------------------------------------------------------------


def test_live_place_topic_with_attachment_token_and_ros_echo(pair, codecs):
    from lensd.cli import ros_echo as rosecho

    robot, other, ep = pair
    cfg = RosConfig(enabled=True, distro="jazzy", domain_id=4)
    pub = ros.RosPublisher(robot, cfg, "r1", codec=codecs["jazzy"], env={})
    try:
        tokens = {str(r.ok.key_expr) for r in other.session.liveliness().get("@ros2_lv/4/**", timeout=2.0) if r.ok}
        assert pub.plan.place.token in tokens
        parser = argparse.ArgumentParser()
        rosecho.add_arguments(parser.add_subparsers())
        args = parser.parse_args(["ros-echo", "--connect", ep, "--distro", "jazzy", "--domain-id", "4",
                                  "--only", "place", "--json", "--count", "2", "--duration", "10"])
        stop = threading.Event()

        def keep_publishing() -> None:
            while not stop.is_set():
                pub.publish_place(place(), time.time_ns())
                pub.publish_place(place(status="no_estimate"), time.time_ns())
                stop.wait(0.1)

        t = threading.Thread(target=keep_publishing, daemon=True)
        t.start()
        out, err = io.StringIO(), io.StringIO()
        try:
            rc = rosecho.echo_main(args, out, err)
        finally:
            stop.set()
            t.join()
        assert rc == 0, err.getvalue()
        lines = [json.loads(x) for x in out.getvalue().splitlines()]
        assert len(lines) == 2 and all(x["type"] == ros.PLACE_TYPE for x in lines)
        assert all(x["attachment"] is not None and x["attachment"]["gid"] == pub.plan.place.gid.hex() for x in lines)
        results = [x["message"]["results"] for x in lines]
        assert [{"class_id": "0123456789abcdef/17", "score": 0.9}, {"class_id": "0123456789abcdef/18", "score": 0.7},
                {"class_id": "0123456789abcdef/3", "score": 0.2}] in results or [] in results
        assert pub.counters["place"] >= 2
        # the text form
        m = codecs["jazzy"].decode(codecs["jazzy"].place_cdr((1, 2), "map", ros.place_hypotheses(place())),
                                   ros.PLACE_TYPE)
        assert rosecho.place_line("/lensd/place", 3, m) == \
            "place /lensd/place seq 3 stamp 1.000000002: 0123456789abcdef/17 0.9, 0123456789abcdef/18 0.7, 0123456789abcdef/3 0.2"
    finally:
        pub.undeclare()


def test_live_initialpose_on_the_rmw_zenoh_key(pair, codecs):
    robot, other, _ep = pair
    c = codecs["jazzy"]
    cfg = RosConfig(enabled=True, distro="jazzy", domain_id=4)
    pub = ros.RosPublisher(robot, cfg, "r1", codec=c, env={})
    got: list = []
    bad: list = []
    assert pub.subscribe_initialpose(got.append, lambda k, why: bad.append((k, why)))
    key = f"4/initialpose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/{POSE_HASH}"
    assert pub.plan.initialpose.key == key
    try:
        tokens = {str(r.ok.key_expr) for r in other.session.liveliness().get("@ros2_lv/4/**", timeout=2.0) if r.ok}
        assert pub.plan.initialpose.token in tokens
        gid = bytes(range(16))
        zpub = other.session.declare_publisher(key)
        assert wait_until(lambda: zpub.matching_status.matching)
        zpub.put(initialpose_cdr(c, 5.0, 1.0, 0.2), attachment=ros.attachment(1, time.time_ns(), gid))
        zpub.put(b"\x00\x01\x00\x00garbage", attachment=ros.attachment(2, time.time_ns(), gid))
        assert wait_until(lambda: got and bad)
        zpub.undeclare()
    finally:
        pub.undeclare()
    assert (got[0].x, got[0].y) == (5.0, 1.0)
    assert bad[0][0] == key and pub.counters["initialpose"] == 1 and pub.counters["initialpose_bad"] == 1


# --- a running daemon: place topic, /initialpose, host power -----------------------------------


def test_daemon_publishes_places_takes_initialpose_and_host_power(tmp_path):
    pytest.importorskip("filterpy")
    from helpers import Collector, connect_when_up, start_daemon, stop
    from test_daemon import _RawCollector
    from test_hostpower import nano_tree

    from lensd.io import mapfile, synth
    from lensd.io.eventfiles import write_events_npz
    from lensd.maps.demo import train_route_map

    d = tmp_path / "route"
    d.mkdir()
    pair = synth.generate_route(synth.RouteConfig(seed=4, duration_s=8.0))
    m = train_route_map(pair, sequence_length=3)
    mapfile.save(m, d / "a.lensmap")
    write_events_npz(d / "query.npz", pair.query.events)
    sysfs = tmp_path / "sys"
    nano_tree(sysfs)
    cfg = tmp_path / "ros.toml"
    cfg.write_text('[ros]\nenabled = true\ndistro = "jazzy"\ndomain_id = 0\ninitialpose_max_m = 5.0\n'
                   f'[track]\nenabled = true\n[power]\nhost_root = "{sysfs}"\n[zenoh]\nstatus_period_s = 0.5\n')
    p, port, _ = start_daemon(d, tmp_path, robot="rosbot", extra=("--config", str(cfg)))
    codec = ros.Codec(ros.load_typestore("jazzy"), "jazzy")
    place_key = f"0/lensd/place/vision_msgs::msg::dds_::Classification_/{codec.rihs01(ros.PLACE_TYPE)}"
    diag_key = f"0/diagnostics/diagnostic_msgs::msg::dds_::DiagnosticArray_/{codec.rihs01(ros.DIAGNOSTICS_TYPE)}"
    init_key = f"0/initialpose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/{POSE_HASH}"
    try:
        with connect_when_up(port) as bus:
            raw = _RawCollector(bus, "0/**")
            power = Collector(bus, "lensd/rosbot/power/host")
            assert raw.wait(lambda g: len([x for x in g if x[0] == place_key]) >= 3), [x[0] for x in raw.got]
            places = [codec.decode(x[1], ros.PLACE_TYPE) for x in raw.got if x[0] == place_key]
            assert all(x[2] is not None and len(x[2]) == 33 for x in raw.got if x[0] == place_key)
            ids = {ros.parse_class_id(h.class_id)[0] for msg in places for h in msg.results}
            assert ids <= {m.map_id} and any(msg.results for msg in places)
            # power of the (fake) Jetson beside the chip's
            assert power.wait(lambda g: len(g) >= 1)
            assert power.got[0][1]["source"] == "host" and power.got[0][1]["tracks"]["POM_5V_IN"] == pytest.approx(4.612)
            # an initial pose on the route, then one 1 km away
            zpub = bus.session.declare_publisher(init_key)
            gid = bytes(range(16))
            x, y = m.places[5].position
            zpub.put(initialpose_cdr(codec, x + 0.5, y, 0.0), attachment=ros.attachment(1, time.time_ns(), gid))

            def ros_status():
                return bus.get("lensd/rosbot/status", timeout=3)[0].decode()["ros"]

            assert wait_until(lambda: (ros_status().get("initialpose_last") or "").startswith("seeded"), 10)
            zpub.put(initialpose_cdr(codec, 1000.0, 1000.0, 0.0), attachment=ros.attachment(2, time.time_ns(), gid))
            assert raw.wait(lambda g: any(k == diag_key and "initial pose refused" in
                                          codec.decode(pl, ros.DIAGNOSTICS_TYPE).status[0].message for k, pl, _a in g))
            st = ros_status()
            assert st["initialpose"] == 2 and st["initialpose_refused"] == 1 and st["place"] >= 3
            assert "from the route" in st["initialpose_last"]
            zpub.undeclare()
    finally:
        rc, _, out = stop(p)
    assert rc == 0, out
    assert "initial pose: track re-seeded" in out and "initial pose refused" in out and "host power" in out
