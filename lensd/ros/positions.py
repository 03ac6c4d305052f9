"""Positions recorded beside the events: a ROS 2 position topic, over zenoh, to a CSV.

While ``lensd record`` streams the device's events it can also subscribe to the robot's
odometry, pose or GPS topic (``--positions-topic``) and write ``FILE.positions.csv`` beside
``FILE.npy``: ``t,x,y`` (metres, the message's frame) or ``t,lat,lon`` (degrees, from a
``NavSatFix``), ``t`` in seconds **on the device clock**, which is what
:func:`lensd.teach.route.parse_positions` and every ``--events`` command expect. ``train``,
``eval`` and ``map extend --events FILE`` then find the CSV by its name.

The clock: a message's ``header.stamp`` is ROS time (the robot's wall clock). The recorder
keeps a :class:`LiveClock`, a (wall ns, device µs) pair read back to back and refreshed
after every device read, and maps a stamp ``w`` to ``d0 + rate * (w - w0)`` from the latest
pair (``rate``: device µs per wall µs over the recent pairs — 1 on a chip, ``speed`` on a
software Speck that keeps up, less on one that does not). Refreshing per read keeps the
host's clock slews out of it; the first pair is the recording's own anchor in ``FILE.npy.json``.

Bounded and robust by construction: one row is appended (and flushed) per message, nothing
is held; samples wait in the bus's bounded queue (the oldest dropped and counted when the
writer falls behind); a payload that is not the message, a NavSatFix without a fix, a stamp
before the device's time 0 are each counted and skipped, with one log line per kind of
problem, and never stop the recording.

Keys: the same ``[ros]`` settings as the ROS output (:mod:`lensd.ros.formats`). For ``rmw_zenoh``
the subscription is ``<domain>/<topic>/*/*``: any message type and any type hash, so a
distro mismatch does not silence it and the type can be read from the key (``--positions-
type auto``); for the ``bridge`` the key carries no type, so it must be given.
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from lensd.ros import formats as ros
from lensd.teach.route import ClockAnchor

KINDS: dict[str, str] = {
    "odometry": "nav_msgs/msg/Odometry",
    "pose": "geometry_msgs/msg/PoseStamped",
    "pose_cov": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "navsatfix": "sensor_msgs/msg/NavSatFix",
}
"""``--positions-type`` names and the ROS message each stands for."""

_KIND_OF_DDS = {ros.dds_type_name(t): k for k, t in KINDS.items()}
SUFFIX = ".positions.csv"
STAMP_SOURCES = ("header", "arrival")
MAX_STAMP_SKEW_S = 5.0
"""A header stamp further than this from the host's clock at the sample's arrival is not
used (counted ``off_clock``, said once): a position is sent milliseconds after it is taken,
so such a stamp means the robot's clock and the recording host's disagree, the graph runs on
sim time, or the bytes are not a stamp at all. ``--positions-stamp arrival`` is the way out."""


def beside_path(events: str | os.PathLike[str]) -> Path:
    """``FILE.npy`` -> ``FILE.npy.positions.csv``: where a recording's positions are kept."""
    return Path(str(events) + SUFFIX)


# --- the clock ---------------------------------------------------------------------------------


class LiveClock:
    """Wall-clock ns -> device µs from the latest (wall, device) pair, at the rate the pairs
    kept show. Thread-safe: the recording loop observes, the subscriber's thread converts.
    (The recording's fixed anchor, as its sidecar keeps it, is
    :class:`lensd.teach.route.ClockAnchor`; this clock's ``first`` pair is what is written there.)

    Why the observed rate and not the nominal one (``rate``: 1 on a chip, ``speed`` on the
    software Speck): a software Speck on a host too slow for its speed holds its clock back
    to what it has replayed (:meth:`lensd.devices.sim.SimDevice.now_us`), so its clock runs
    slower than nominal, and a stamp between two pairs extrapolated at the nominal rate would
    run ahead of the events. The rate is the slope over the pairs of the last ``KEEP`` observations
    (pairs come once per bin); until two pairs are apart, the nominal rate. On a chip the two
    agree to the pairs' jitter over that span.
    """

    KEEP = 16

    def __init__(self, rate: float = 1.0) -> None:
        if not rate > 0:
            raise ValueError(f"clock rate must be > 0, got {rate}")
        self.rate = float(rate)
        self._lock = threading.Lock()
        self._pairs: deque[tuple[int, int]] = deque(maxlen=self.KEEP)
        self.first: tuple[int, int] | None = None

    def observe(self, wall_ns: int, device_us: int) -> None:
        with self._lock:
            pair = (int(wall_ns), int(device_us))
            self._pairs.append(pair)
            if self.first is None:
                self.first = pair

    def observed_rate(self) -> float:
        """Device µs per wall µs over the pairs kept (the nominal rate until two are apart)."""
        with self._lock:
            return self._rate()

    def _rate(self) -> float:
        return _slope(self._pairs[0], self._pairs[-1], self.rate) if self._pairs else self.rate

    def anchor(self, *, observed: bool = False) -> ClockAnchor | None:
        """The first pair as the recording's anchor (what its sidecar keeps), or None; at
        the nominal rate, or with ``observed`` (a finished recording) at the rate from the
        first pair to the latest: the one a software Speck slower than its speed kept."""
        with self._lock:
            if self.first is None:
                return None
            rate = _slope(self.first, self._pairs[-1], self.rate) if observed else self.rate
            return ClockAnchor(self.first[0] / 1e9, self.first[1], rate)

    def device_us(self, wall_ns: int) -> int | None:
        """The device time of a wall-clock instant, or None before any pair was observed."""
        with self._lock:
            if not self._pairs:
                return None
            (w, d), rate = self._pairs[-1], self._rate()
        return int(ClockAnchor(w / 1e9, d, rate).device_us_at(int(wall_ns) // 1000))  # the sidecar's rule


def _slope(a: tuple[int, int], b: tuple[int, int], default: float) -> float:
    """Device µs per wall µs from pair ``a`` to pair ``b`` (wall ns, device µs); ``default``
    when they are not apart on both clocks (one pair, or a device clock that restarted)."""
    (w0, d0), (w1, d1) = a, b
    return (d1 - d0) / ((w1 - w0) / 1000.0) if w1 > w0 and d1 > d0 else float(default)


def observe_device(anchor: LiveClock, dev: Any, wall_ns: Callable[[], int] = time.time_ns,
                   mark: int | None = None) -> None:
    """Pair the device's clock with the wall clock: ``dev.now_us()`` between two wall
    readings (their middle), or, for a device without ``now_us``, ``mark`` (its last
    watermark, a little behind) against the wall clock now."""
    now = getattr(dev, "now_us", None)
    if callable(now):
        best = None
        for _ in range(3):  # the tightest of three brackets: a preemption inside one is not taken
            w1 = wall_ns()
            d = int(now())
            w2 = wall_ns()
            if best is None or w2 - w1 < best[0]:
                best = (w2 - w1, (w1 + w2) // 2, d)
        anchor.observe(best[1], best[2])
    elif mark is not None:
        anchor.observe(wall_ns(), int(mark))


# --- messages -> fixes -----------------------------------------------------------------------


@dataclass(frozen=True)
class Fix:
    """One position: the message's stamp (ns, ROS time; 0 = unstamped) and (x, y) metres or
    (lat, lon) degrees."""

    stamp_ns: int
    a: float
    b: float


def fix_from_message(kind: str, msg: Any) -> Fix | None:
    """The position a decoded message holds, or None when it holds none (a NavSatFix whose
    status is below 0, i.e. no fix, or coordinates that are not finite / not on Earth)."""
    st = msg.header.stamp
    stamp = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    if kind == "navsatfix":
        if int(msg.status.status) < 0:
            return None
        a, b = float(msg.latitude), float(msg.longitude)
        if not (math.isfinite(a) and math.isfinite(b) and -90 <= a <= 90 and -180 <= b <= 180):
            return None
        return Fix(stamp, a, b)
    if kind == "odometry" or kind == "pose_cov":
        p = msg.pose.pose.position
    elif kind == "pose":
        p = msg.pose.position
    else:
        raise ros.RosError(f"unknown positions type {kind!r}: one of {', '.join(KINDS)}")
    a, b = float(p.x), float(p.y)
    if not (math.isfinite(a) and math.isfinite(b)):
        return None
    return Fix(stamp, a, b)


# --- keys --------------------------------------------------------------------------------------


def subscription(cfg: Any, topic: str, kind: str | None, env: Mapping[str, str] | None = None) -> tuple[str, str]:
    """(fully qualified topic, zenoh key expression) for a position topic under the
    ``[ros]`` settings ``cfg``. rmw_zenoh: ``<domain>/<topic>/<type or *>/*`` (any type
    hash); bridge: the bridge's key (``kind`` must then be given: the key has no type)."""
    if cfg.flavour == "bridge":
        if kind is None:
            raise ros.RosError("the bridge's keys carry no message type: give --positions-type")
        full = ros.resolve_topic(topic, "/", cfg.node_name)
        return full, ros.bridge_key(full, cfg.namespace)
    if cfg.flavour != "rmw_zenoh":
        raise ros.RosError(f"flavour {cfg.flavour!r}: must be one of {', '.join(ros.FLAVOURS)}")
    full = ros.resolve_topic(topic, cfg.namespace, cfg.node_name)
    domain = ros.resolve_domain_id(cfg.domain_id, env)
    dds = "*" if kind is None else ros.dds_type_name(KINDS[kind])
    return full, f"{domain}/{full.strip('/')}/{dds}/*"


def kind_of_key(key: str) -> str | None:
    """The positions type an rmw_zenoh data key names (its type chunk), or None."""
    parts = key.rsplit("/", 2)
    return _KIND_OF_DDS.get(parts[1]) if len(parts) == 3 else None


# --- the CSV -------------------------------------------------------------------------------------


def header_for(kind: str) -> str:
    return "t,lat,lon" if kind == "navsatfix" else "t,x,y"


class PositionsCsv:
    """``t,x,y`` / ``t,lat,lon`` rows appended one at a time (t in device seconds, µs
    resolution, as :meth:`lensd.teach.route.Track.to_csv` writes them). Opened on the first row,
    since with ``--positions-type auto`` the header is known only then; with ``append`` an
    existing file is continued and must have the same header."""

    def __init__(self, path: str | os.PathLike[str], *, append: bool = False) -> None:
        self.path = Path(path)
        self.append = append
        self.header: str | None = None
        self.rows = 0
        self._f: Any = None

    def write(self, kind: str, t_us: int, a: float, b: float) -> bool:
        """Append one row; False (nothing written) when ``kind`` needs another header than
        the file already has."""
        head = header_for(kind)
        if self._f is None:
            self._open(head)
        if head != self.header:
            return False
        digits = 8 if kind == "navsatfix" else 4  # 1e-8 degrees is ~1 mm, like 1e-4 m
        self._f.write(f"{t_us / 1e6:.6f},{a:.{digits}f},{b:.{digits}f}\n")
        self._f.flush()
        self.rows += 1
        return True

    def _open(self, head: str) -> None:
        existing = ""
        if self.append and self.path.is_file() and self.path.stat().st_size:
            with open(self.path, encoding="utf-8") as f:
                existing = f.readline().strip()
        self._f = open(self.path, "a" if existing else "w", encoding="utf-8")
        self.header = existing or head
        if not existing:
            self._f.write(head + "\n")
            self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            self._f = None


# --- the recorder --------------------------------------------------------------------------------


class PositionsRecorder:
    """Subscribes to one position topic on ``bus`` (a :class:`lensd.bus.session.Bus`) and appends a
    CSV row per message, its stamp converted to device time with ``anchor``.

    ``kind`` is a :data:`KINDS` name or None (rmw_zenoh: from each sample's key). ``stamp``
    ``"header"`` uses the message's stamp (arrival time for an unstamped one, counted),
    ``"arrival"`` the wall clock when the sample arrived. ``log(event, **fields)`` is called
    once per kind of problem (default: the ``lensd.positions`` structlog logger);
    ``wall_ns`` is the wall clock. Counters in :attr:`counters`; :meth:`close` returns the
    summary written into the recording's sidecar.
    """

    def __init__(self, bus: Any, cfg: Any, topic: str, path: str | os.PathLike[str], anchor: LiveClock, *,
                 kind: str | None = None, stamp: str = "header", append: bool = False, codec: ros.Codec | None = None,
                 env: Mapping[str, str] | None = None, wall_ns: Callable[[], int] = time.time_ns,
                 log: Callable[..., None] | None = None, maxsize: int = 4096) -> None:
        if kind is not None and kind not in KINDS:
            raise ros.RosError(f"positions type {kind!r}: one of auto, {', '.join(KINDS)}")
        if stamp not in STAMP_SOURCES:
            raise ros.RosError(f"stamp source {stamp!r}: one of {', '.join(STAMP_SOURCES)}")
        self.cfg = cfg
        self.kind = kind
        self.stamp = stamp
        self.anchor = anchor
        self.codec = codec or ros.Codec(ros.load_typestore(cfg.distro), cfg.distro)
        self.topic, self.key = subscription(cfg, topic, kind, env)
        self.csv = PositionsCsv(path, append=append)
        self._wall_ns = wall_ns
        self._log = log or _default_log
        self._said: set[str] = set()
        self._lock = threading.Lock()
        self.counters = {"received": 0, "written": 0, "no_fix": 0, "undecodable": 0, "other_type": 0,
                         "off_clock": 0, "before_start": 0, "unstamped": 0, "dropped": 0}
        self.kinds_seen: set[str] = set()
        self._sub = bus.subscribe(self.key, self._on_sample, maxsize=maxsize)

    def _once(self, what: str, event: str, **fields: Any) -> None:
        if what not in self._said:
            self._said.add(what)
            self._log(event, topic=self.topic, **fields)

    def _on_sample(self, sample: Any) -> None:
        """One sample (a :class:`lensd.bus.session.Received`), on the bus's worker thread."""
        arrival = self._wall_ns()
        with self._lock:
            self._handle(sample, arrival)

    def _handle(self, sample: Any, arrival_ns: int) -> None:
        c = self.counters
        c["received"] += 1
        if getattr(sample, "kind", "put") != "put":
            return
        kind = self.kind
        if self.cfg.flavour == "rmw_zenoh":
            from_key = kind_of_key(sample.key)
            if from_key is None or (kind is not None and from_key != kind):
                c["other_type"] += 1
                self._once("type:" + sample.key, "positions: samples of another message type, skipped",
                           key=sample.key, expected=KINDS[kind] if kind else ", ".join(KINDS.values()))
                return
            kind = from_key
        assert kind is not None
        try:
            msg = self.codec.decode(sample.payload, KINDS[kind])
            fix = fix_from_message(kind, msg)
        except (ros.RosError, AttributeError, TypeError, ValueError, OverflowError) as exc:
            c["undecodable"] += 1
            self._once("decode", "positions: a sample that is not the message, skipped (further ones are counted)",
                       key=sample.key, error=str(exc))
            return
        if fix is None:
            c["no_fix"] += 1
            self._once("nofix", "positions: messages without a position (NavSatFix without a fix, or not finite), "
                       "skipped", key=sample.key)
            return
        wall = arrival_ns
        if self.stamp == "header":
            if fix.stamp_ns <= 0:
                c["unstamped"] += 1
                self._once("unstamped", "positions: unstamped messages, arrival time used")
            else:
                skew = (fix.stamp_ns - arrival_ns) / 1e9
                if abs(skew) > MAX_STAMP_SKEW_S:
                    c["off_clock"] += 1
                    self._once("skew", f"positions: header stamps more than {MAX_STAMP_SKEW_S:g} s from this host's "
                               "clock (robot clock not synchronised, or sim time?), skipped; --positions-stamp "
                               "arrival uses the arrival time", skew_s=round(skew, 3))
                    return
                wall = fix.stamp_ns
        t_us = self.anchor.device_us(wall)
        if t_us is None or t_us < 0:
            c["before_start"] += 1
            self._once("early", "positions: messages stamped before the device's time 0, skipped")
            return
        if not self.csv.write(kind, t_us, fix.a, fix.b):
            c["other_type"] += 1
            self._once("header", "positions: the CSV being appended to has another header, skipped",
                       file=str(self.csv.path), header=self.csv.header, needs=header_for(kind))
            return
        self.kinds_seen.add(kind)
        c["written"] += 1

    def close(self) -> dict[str, Any]:
        """Stop listening, close the CSV; the summary for the sidecar."""
        try:
            self.counters["dropped"] = int(self._sub.dropped)
        except Exception:  # noqa: BLE001 - a stand-in subscription without counters
            pass
        self._sub.undeclare()
        with self._lock:
            self.csv.close()
        return {"file": self.csv.path.name, "topic": self.topic, "key": self.key, "flavour": self.cfg.flavour,
                "types": sorted(KINDS[k] for k in self.kinds_seen), "stamp": self.stamp,
                "header": self.csv.header, "rows": self.csv.rows, **self.counters}


def _default_log(event: str, **fields: Any) -> None:
    import structlog

    structlog.get_logger("lensd.positions").warning(event, **fields)


def summary_text(s: Mapping[str, Any]) -> str:
    """One line for ``lensd record``'s output."""
    skipped = {k: s[k] for k in ("no_fix", "undecodable", "other_type", "off_clock", "before_start", "dropped") if s.get(k)}
    return (f"positions: {s['rows']} rows from {s['topic']} ({', '.join(s['types']) or 'no messages'}) -> {s['file']}"
            + (f"; skipped {', '.join(f'{v} {k}' for k, v in skipped.items())}" if skipped else "")
            + (f"; {s['unstamped']} unstamped (arrival time)" if s.get("unstamped") else ""))
