"""Positions from a rosbag2 file (``--positions-bag BAG --positions-topic /odom``).

A ROS team has bags, not CSVs. This reads one topic of a rosbag2 directory (or its single
storage file) through ``rosbags`` (pure Python; the ``lensd[ros]`` extra), sqlite3 or mcap
storage alike, and returns a :class:`lensd.teach.route.Track` **on the wall clock** (µs
since the unix epoch), which :func:`lensd.teach.build.device_track` puts on the recording's
device clock with the recording's anchor, exactly as for a wall-clock CSV.

Types: ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped``,
``geometry_msgs/msg/PoseWithCovarianceStamped`` (x, y metres in the message's frame) and
``sensor_msgs/msg/NavSatFix`` (lat, lon projected about ``origin`` or the first fix; fixes
with status < 0 skipped) — the same as ``lensd record --positions-topic``
(:data:`lensd.ros.positions.KINDS`, :func:`lensd.ros.positions.fix_from_message`).

Time: ``stamp="header"`` takes each message's ``header.stamp`` (ROS time; an unstamped
message takes the bag's receive time, counted), ``stamp="bag"`` the bag's receive time
(what ``ros2 bag record`` wrote; the way out for a bag recorded on sim time, whose header
stamps are not unix times).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from lensd.errors import missing_package
from lensd.ros import positions as rospositions
from lensd.teach import route

STAMPS = ("header", "bag")
_KIND_OF_TYPE = {t: k for k, t in rospositions.KINDS.items()}


def _typestore() -> Any:
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise missing_package("--positions-bag", "rosbags", "ros") from None
    return get_typestore(Stores.ROS2_JAZZY)  # the four position types are the same on every distro


def _reader(path: Path) -> Any:
    try:
        from rosbags.rosbag2 import Reader
    except ImportError:
        raise missing_package("--positions-bag", "rosbags", "ros") from None
    try:
        return Reader(path)
    except Exception as exc:  # rosbags raises its own ReaderError, and OSError / KeyError on odd files
        raise route.PositionsError(f"{path}: not a rosbag2 bag ({type(exc).__name__}: {exc})") from None


def read_bag_positions(path: str | os.PathLike[str], topic: str, *, stamp: str = "header",
                       origin: tuple[float, float] | None = None) -> tuple[route.Track, dict[str, Any]]:
    """(the track on the wall clock, a summary) of ``topic`` in the bag at ``path``.

    PositionsError, naming the bag, when it cannot be read, has no such topic (the message
    lists the topics it has, with their types), the topic's type is not a position type, or
    fewer than two positions remain; for header stamps that are not unix times (a bag on
    sim time) it says to use ``stamp="bag"``."""
    if stamp not in STAMPS:
        raise ValueError(f"stamp must be one of {', '.join(STAMPS)}, got {stamp!r}")
    p = Path(path)
    if not p.exists():
        raise route.PositionsError(f"{p}: no such bag")
    want = "/" + topic.strip("/")
    ts = _typestore()
    reader = _reader(p)
    try:
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags' errors are several unrelated types
        raise route.PositionsError(f"{p}: cannot open the bag ({type(exc).__name__}: {exc})") from None
    try:
        conns = [c for c in reader.connections if c.topic == want]
        if not conns:
            have = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections)) or "none"
            raise route.PositionsError(f"{p}: no topic {want} in the bag (its topics: {have})")
        kinds = {_KIND_OF_TYPE.get(c.msgtype) for c in conns}
        if None in kinds or len(kinds) != 1:
            raise route.PositionsError(
                f"{p}: {want} is {', '.join(sorted({c.msgtype for c in conns}))}, not one of "
                f"{', '.join(rospositions.KINDS.values())}")
        (kind,) = kinds
        c = {"messages": 0, "no_fix": 0, "undecodable": 0, "unstamped": 0}
        t_ns: list[int] = []
        ab: list[tuple[float, float]] = []
        for conn, bag_ns, raw in reader.messages(connections=conns):
            c["messages"] += 1
            try:
                fix = rospositions.fix_from_message(kind, ts.deserialize_cdr(raw, conn.msgtype))
            except Exception:  # noqa: BLE001 - a corrupt message is counted, not fatal
                c["undecodable"] += 1
                continue
            if fix is None:
                c["no_fix"] += 1
                continue
            when = int(bag_ns)
            if stamp == "header":
                if fix.stamp_ns > 0:
                    when = fix.stamp_ns
                else:
                    c["unstamped"] += 1
            t_ns.append(when)
            ab.append((fix.a, fix.b))
    finally:
        reader.close()
    if len(t_ns) < 2:
        raise route.PositionsError(f"{p}: {want} holds {len(t_ns)} usable position(s) of {c['messages']} messages "
                                   f"({c['no_fix']} without a fix, {c['undecodable']} undecodable); a track needs 2")
    t_us = np.asarray(t_ns, dtype=np.int64) // 1000
    a = np.asarray(ab, dtype=np.float64)
    order = np.argsort(t_us, kind="stable")
    t_us, a = t_us[order], a[order]
    keep = np.concatenate([[True], np.diff(t_us) > 0])  # repeated times keep the first fix
    t_us, a = t_us[keep], a[keep]
    if t_us[0] / 1e6 < route.WALL_CLOCK_MIN_S:
        raise route.PositionsError(
            f"{p}: {want}'s {'header stamps' if stamp == 'header' else 'receive times'} start at "
            f"{t_us[0] / 1e6:.3f} s, not a unix time (a bag on sim time?)"
            + ("; --positions-stamp bag uses the bag's receive times" if stamp == "header" else ""))
    if kind == "navsatfix":
        org = origin if origin is not None else (float(a[0, 0]), float(a[0, 1]))
        track = route.Track(t_us, route.project(a[:, 0], a[:, 1], org), org)
    else:
        track = route.Track(t_us, a, None)
    summary = {"bag": str(p), "topic": want, "type": rospositions.KINDS[kind], "stamp": stamp,
               "positions": len(t_us), **c}
    return track, summary


def read_positions_bag(path, topic: str, *, origin: tuple[float, float] | None = None, recording=None,
                       stamp: str = "header", anchor: route.ClockAnchor | None = None) -> tuple[route.Track, dict]:
    """Positions from a bag's ``topic`` (:func:`read_bag_positions`), on the wall clock, then
    on the device clock of ``recording`` when one is given, with its anchor (``anchor`` or
    the recording's sidecar) like a wall-clock CSV (:func:`lensd.teach.build.device_track`).
    Returns (track, the bag summary)."""
    from lensd.teach.build import device_track

    track, summary = read_bag_positions(path, topic, stamp=stamp, origin=origin)
    if recording is None:
        return track, summary
    return device_track(track, recording, "wall", anchor=anchor, where=f"{path} {summary['topic']}"), summary


def summary_text(s: dict[str, Any]) -> str:
    skipped = [f"{s[k]} {k.replace('_', ' ')}" for k in ("no_fix", "undecodable") if s.get(k)]
    return (f"positions: {s['positions']} from {s['topic']} ({s['type']}, {s['stamp']} stamps) in {s['bag']}"
            + (f"; skipped {', '.join(skipped)}" if skipped else "")
            + (f"; {s['unstamped']} unstamped (bag time)" if s.get("unstamped") else ""))
