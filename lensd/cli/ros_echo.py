"""``lensd ros-echo``: what lensd publishes for ROS 2, received and decoded without ROS.

It computes the same keys as the daemon from the same ``[ros]`` settings (a ``--config``
file, then the flags), subscribes to them on zenoh, and decodes every sample with rosbags:
the round trip a user without a ROS install can run, and the first thing to try when
``ros2 topic echo`` shows nothing. For rmw_zenoh it also listens on the same topic and type
under *any* type hash, and says so when samples arrive under another distribution's hash
(the usual cause of silence), and it checks the 33-byte attachment that rmw_zenoh's
subscribers require.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any, TextIO

from lensd.cli.common import add_config_argument, add_connect_argument
from lensd.config import DEFAULT_LISTEN, ConfigError, RosConfig, ZenohConfig, endpoint_problem, load_config
from lensd.errors import EX_CONFIG, EX_UNAVAILABLE, LensdError
from lensd.ros import formats as ros

EXIT_OK, EXIT_NOTHING = 0, EX_UNAVAILABLE  # nothing heard: the daemon (or its ROS output) not reachable
LEVELS = {ros.LEVEL_OK: "OK", ros.LEVEL_WARN: "WARN", ros.LEVEL_ERROR: "ERROR", ros.LEVEL_STALE: "STALE"}


def add_arguments(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    e = subparsers.add_parser(
        "ros-echo",
        help="receive lensd's ROS 2 messages over zenoh and decode them (no ROS needed)",
        description="Subscribe to the ROS 2 pose, place and diagnostics keys lensd publishes (from the [ros] settings) "
                    "and print each message decoded with rosbags.",
    )
    add_config_argument(e, "its [ros] settings are used")
    add_connect_argument(e, f"zenoh endpoint to connect to, repeatable (default {DEFAULT_LISTEN})")
    e.add_argument("--flavour", choices=ros.FLAVOURS, help="rmw_zenoh or bridge keys (default: the config's ros.flavour)")
    e.add_argument("--distro", choices=ros.DISTROS, help="rmw_zenoh: the graph's ROS 2 distro (default: the config's ros.distro)")
    e.add_argument("--domain-id", type=int, help="ROS domain id (default: ROS_DOMAIN_ID, else 0)")
    e.add_argument("--namespace", help="the ROS namespace of the topics (default: the config's ros.namespace)")
    e.add_argument("--topic", help="the pose topic (default lensd/pose)")
    e.add_argument("--only", choices=("pose", "diagnostics", "place"), help="one of the topics only")
    e.add_argument("--json", action="store_true", help="one JSON object a message")
    e.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    e.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    e.set_defaults(func=echo_main)


def _ros_config(a: argparse.Namespace) -> RosConfig:
    over: dict[str, Any] = {}
    for opt, key in (("flavour", "flavour"), ("distro", "distro"), ("domain_id", "domain_id"),
                     ("namespace", "namespace"), ("topic", "topic")):
        v = getattr(a, opt, None)
        if v is not None:
            over[f"ros.{key}"] = v
    return load_config(a.config, over).ros


def pose_line(topic: str, seq: int | None, msg: Any) -> str:
    p = msg.pose.pose
    c = msg.pose.covariance
    yaw = 2.0 * math.atan2(p.orientation.z, p.orientation.w)
    st = msg.header.stamp
    return (f"pose {topic} seq {seq if seq is not None else '-'} stamp {st.sec}.{st.nanosec:09d} "
            f"frame {msg.header.frame_id} x {p.position.x:.3f} y {p.position.y:.3f} yaw {yaw:.3f} "
            f"var x {c[0]:.4g} y {c[7]:.4g} yaw {c[35]:.4g}")


def place_line(topic: str, seq: int | None, msg: Any) -> str:
    st = msg.header.stamp
    hyps = ", ".join(f"{h.class_id} {h.score:.4g}" for h in msg.results) or "no estimate"
    return f"place {topic} seq {seq if seq is not None else '-'} stamp {st.sec}.{st.nanosec:09d}: {hyps}"


def diagnostics_line(topic: str, seq: int | None, msg: Any) -> str:
    parts = []
    for s in msg.status:
        kv = {v.key: v.value for v in s.values}
        parts.append(f"{LEVELS.get(s.level, s.level)} {s.name!r} ({s.hardware_id}): {s.message} "
                     f"[state {kv.get('state', '?')}, map {kv.get('map_id') or '-'}, bins {kv.get('bins', '?')}, "
                     f"errors {kv.get('errors', '?')}]")
    return f"diagnostics {topic} seq {seq if seq is not None else '-'}: " + "; ".join(parts)


def echo_main(a: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    import zenoh

    from lensd.bus.session import Bus, BusError
    from lensd.daemon.log import configure_logging

    configure_logging("warning", "auto", stream=sys.stderr)
    connect = tuple(a.connect or (DEFAULT_LISTEN,))
    for ep in connect:
        problem = endpoint_problem(ep)
        if problem:
            print(f"lensd ros-echo: --connect {ep!r} {problem}", file=err)
            return 2
    try:
        cfg = _ros_config(a)
        codec = ros.Codec(ros.load_typestore(cfg.distro), cfg.distro)
    except ConfigError as exc:
        print(f"lensd ros-echo: {exc}", file=err)
        return EX_CONFIG
    except LensdError as exc:
        print(f"lensd ros-echo: {exc}", file=err)
        return exc.exit_code
    try:
        bus = Bus.open(ZenohConfig(mode="client", listen=(), connect=connect, scouting=False, gossip=False))
    except BusError as exc:
        print(f"lensd ros-echo: cannot reach {', '.join(connect)}: {exc}", file=err)
        return EX_UNAVAILABLE
    subs: list = []
    try:
        try:
            plan = ros.plan(cfg, codec, bus.zid)
        except ros.RosError as exc:
            print(f"lensd ros-echo: {exc}", file=err)
            return EX_CONFIG
        eps = [ep for name, ep in (("pose", plan.pose), ("diagnostics", plan.diagnostics), ("place", plan.place))
               if ep is not None and a.only in (None, name)]
        for ep in eps:
            # rmw_zenoh: any type hash, so a distribution mismatch is reported instead of silent
            sel = plan.subscription_key(ep)
            subs.append((ep, bus.session.declare_subscriber(sel, zenoh.handlers.RingChannel(256))))
        if not a.json:
            for ep in eps:
                print(f"listening: {ep.topic} ({ep.msgtype}) on {ep.key}", file=err)
        return _loop(a, plan, codec, subs, out, err)
    except KeyboardInterrupt:
        return EXIT_OK
    except BrokenPipeError:
        return EXIT_OK
    finally:
        for _ep, s in subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        bus.close()


def _loop(a: argparse.Namespace, plan: ros.Plan, codec: ros.Codec, subs: list, out: TextIO, err: TextIO) -> int:
    start = time.monotonic()
    got = 0
    warned: set[str] = set()
    while True:
        if a.duration is not None and time.monotonic() - start >= a.duration:
            break
        idle = True
        for ep, sub in subs:
            sample = sub.try_recv()
            if sample is None:
                continue
            idle = False
            key = str(sample.key_expr)
            if key != ep.key:
                if key not in warned:
                    warned.add(key)
                    print(f"lensd ros-echo: samples on {key}: another type hash than {ros.__name__} computes for "
                          f"distro {plan.distro!r} ({ep.key.rsplit('/', 1)[1]}); check ros.distro", file=err)
                continue
            seq = None
            att = None
            if plan.flavour == "rmw_zenoh":
                raw = sample.attachment.to_bytes() if sample.attachment is not None else None
                try:
                    if raw is None:
                        raise ros.RosError("no attachment")
                    seq, ts_ns, gid = ros.parse_attachment(raw)
                    att = {"seq": seq, "source_timestamp_ns": ts_ns, "gid": gid.hex()}
                except ros.RosError as exc:
                    print(f"lensd ros-echo: sample on {key} has no valid rmw_zenoh attachment ({exc}): "
                          "ROS 2 subscribers drop it", file=err)
            try:
                msg = codec.decode(sample.payload.to_bytes(), ep.msgtype)
            except ros.RosError as exc:
                print(f"lensd ros-echo: {exc}", file=err)
                continue
            got += 1
            if a.json:
                print(json.dumps({"topic": ep.topic, "type": ep.msgtype, "key": key, "attachment": att,
                                  "message": ros.message_to_dict(msg)}), file=out)
            elif ep.msgtype == ros.POSE_TYPE:
                print(pose_line(ep.topic, seq, msg), file=out)
            elif ep.msgtype == ros.PLACE_TYPE:
                print(place_line(ep.topic, seq, msg), file=out)
            else:
                print(diagnostics_line(ep.topic, seq, msg), file=out)
            out.flush()
            if a.count is not None and got >= a.count:
                return EXIT_OK
        if idle:
            time.sleep(0.02)
    return EXIT_OK if got else EXIT_NOTHING
