"""``lensd watch`` and ``lensd status``: the fleet seen from a terminal or a script.

Why a client in the daemon's package: an operator on a robot (or a laptop on the
fleet's network) needs "what does every robot think right now" without writing zenoh
code, and the same decoder that the daemon's tests exercise keeps the client honest.

``watch`` subscribes to ``<prefix>/<robot>/**`` and to the robots' liveliness tokens,
then asks every robot's latest messages with one ``get`` (the daemon answers with
its last place, pose, power and status at once, see lensd.bus), and redraws a table
once a second: plain ANSI (home, clear) on a terminal, plain lines otherwise, no
curses. ``--json`` streams each message as one JSON line instead, for scripts.

``status`` asks one robot (or all) for its status once; exit status 1 when nobody
answers in time, so it doubles as a health check in shell scripts.

The rendering functions (:func:`render_table`, :func:`json_line`,
:func:`render_status`) are pure, and :class:`WatchState` does all the bookkeeping
without touching the network, so they are tested on fake messages.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import queue
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, TextIO

from lensd import protocol
from lensd.config import DEFAULT_LISTEN, ConfigError, ZenohConfig, endpoint_problem, robot_id_problem

EXIT_OK = 0
EXIT_NO_REPLY = 1

# --- bookkeeping -------------------------------------------------------------------


@dataclass
class RobotView:
    """Everything known about one robot, from its messages and its liveliness token."""

    robot_id: str
    place: dict[str, Any] | None = None
    pose: dict[str, Any] | None = None
    power: dict[str, Any] | None = None
    status: dict[str, Any] | None = None
    mapinfo: dict[str, Any] | None = None
    map_event: dict[str, Any] | None = None
    seen: float | None = None  # local monotonic time of the newest message
    alive: bool | None = None  # None: no liveliness information yet
    gone_at: float | None = None
    messages: int = 0
    bad: int = 0

    @property
    def map_id(self) -> str | None:
        for src in (self.place, self.status and self.status.get("map"), self.mapinfo, self.pose):
            if isinstance(src, Mapping) and src.get("map_id"):
                return str(src["map_id"])
        return None


_SLOT = {
    protocol.SCHEMA_PLACE: "place",
    protocol.SCHEMA_POSE: "pose",
    protocol.SCHEMA_POWER: "power",
    protocol.SCHEMA_STATUS: "status",
    protocol.SCHEMA_MAPINFO: "mapinfo",
    protocol.SCHEMA_MAP: "map_event",
}


@dataclass
class WatchState:
    """The robots seen so far, keyed by robot id; updated from decoded messages."""

    prefix: str = "lensd"
    robots: dict[str, RobotView] = field(default_factory=dict)
    messages: int = 0
    bad: int = 0
    _last_ids: dict[str, tuple[Any, Any]] = field(default_factory=dict)

    def robot(self, robot_id: str) -> RobotView:
        view = self.robots.get(robot_id)
        if view is None:
            view = self.robots[robot_id] = RobotView(robot_id)
        return view

    def on_message(
        self, key: str, msg: Mapping[str, Any], now: float, *, wall_now: float | None = None, from_query: bool = False
    ) -> bool:
        """Record a decoded message; False if it is a duplicate of the last one on its
        key (the same message arriving both as a live sample and as a query reply).

        For query replies the message may be old: its age is taken from its own
        ``stamp`` against ``wall_now`` (never negative), live samples are "now".
        """
        ident = (msg.get("seq"), msg.get("stamp"))
        if self._last_ids.get(key) == ident:
            return False
        self._last_ids[key] = ident
        parsed = protocol.parse_key(self.prefix, key)
        robot_id = str(msg.get("robot_id") or (parsed[0] if parsed else "?"))
        view = self.robot(robot_id)
        slot = _SLOT.get(str(msg.get("schema")))
        if slot:
            setattr(view, slot, dict(msg))
        seen = now
        if from_query and wall_now is not None and protocol.is_finite_number(msg.get("stamp")):
            seen = now - max(0.0, wall_now - float(msg["stamp"]))
        if view.seen is None or seen > view.seen:
            view.seen = seen
        view.messages += 1
        self.messages += 1
        return True

    def on_bad(self, key: str) -> None:
        self.bad += 1
        parsed = protocol.parse_key(self.prefix, key)
        if parsed:
            self.robot(parsed[0]).bad += 1

    def on_liveliness(self, key: str, alive: bool, now: float) -> None:
        parsed = protocol.parse_key(self.prefix, key)
        if not parsed:
            return
        view = self.robot(parsed[0])
        view.alive = alive
        view.gone_at = None if alive else now


# --- rendering ------------------------------------------------------------------------


def _fmt_age(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    s = max(0.0, seconds)
    if s < 10:
        return f"{s:.1f}s"
    if s < 120:
        return f"{s:.0f}s"
    if s < 7200:
        return f"{s / 60:.0f}m"
    return f"{s / 3600:.0f}h"


def _num(value: Any, fmt: str) -> str:
    return format(value, fmt) if protocol.is_finite_number(value) else "-"


def _cut(text: str, width: int) -> str:
    return text if len(text) <= width else text[: max(1, width - 1)] + "~"


def place_text(place: Mapping[str, Any] | None) -> str:
    if not place:
        return "-"
    status = place.get("status")
    if status == "warming_up":
        return f"warming {place.get('bins_seen', '?')}/{place.get('sequence_length', '?')}"
    if status == "no_estimate":
        return f"none ({place.get('spikes', '?')} spikes)"
    idx = place.get("place")
    name = place.get("name")
    text = "-" if idx is None else str(idx)
    return f"{text} {name}" if name else text


def score_text(place: Mapping[str, Any] | None) -> str:
    if not place or place.get("status") != "ok":
        return "-"
    text = _num(place.get("score"), ".3f")
    if protocol.is_finite_number(place.get("margin")):
        text += f" +{place['margin']:.3f}"
    return text


def pose_text(pose: Mapping[str, Any] | None) -> str:
    if not pose:
        return "-"
    status = str(pose.get("status", "?"))
    pos = pose.get("position")
    if status == "tracking" and isinstance(pos, (list, tuple)) and len(pos) == 2:
        return f"({_num(pos[0], '.1f')}, {_num(pos[1], '.1f')})"
    return status


def power_text(power: Mapping[str, Any] | None) -> str:
    if not power or not protocol.is_finite_number(power.get("total_w")):
        return "-"
    return f"{power['total_w'] * 1000:.2f}"


def alive_text(view: RobotView) -> str:
    if view.alive is None:
        return "?"
    return "yes" if view.alive else "GONE"


COLUMNS = ("ROBOT", "ALIVE", "STATE", "PLACE", "SCORE", "POSE", "POWER mW", "MAP", "AGE")
_WIDTH = {"ROBOT": 16, "STATE": 9, "PLACE": 24, "SCORE": 13, "POSE": 16, "MAP": 14}


def table_rows(state: WatchState, now: float) -> list[tuple[str, ...]]:
    rows: list[tuple[str, ...]] = []
    for rid in sorted(state.robots):
        v = state.robots[rid]
        rows.append(
            (
                rid,
                alive_text(v),
                str(v.status.get("state", "?")) if v.status else "-",
                place_text(v.place),
                score_text(v.place),
                pose_text(v.pose),
                power_text(v.power),
                v.map_id or "-",
                _fmt_age(None if v.seen is None else now - v.seen),
            )
        )
    return rows


def render_table(state: WatchState, now: float, *, title: str = "") -> list[str]:
    """The watch screen as lines: a header, one row per robot, a footer."""
    rows = [tuple(_cut(c, _WIDTH.get(h, 12)) for h, c in zip(COLUMNS, r)) for r in table_rows(state, now)]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(COLUMNS)]
    lines = []
    if title:
        lines.append(title)
    lines.append("  ".join(h.ljust(w) for h, w in zip(COLUMNS, widths)).rstrip())
    for r in rows:
        lines.append("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
    if not rows:
        lines.append("(no robot seen yet)")
    footer = f"{len(rows)} robot{'s' if len(rows) != 1 else ''}, {state.messages} messages"
    if state.bad:
        footer += f", {state.bad} bad"
    lines.append(footer)
    return lines


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    return obj


def json_line(key: str, msg: Mapping[str, Any]) -> str:
    """One message as one JSON line: ``{"key": ..., <the message's fields>}``.
    Strict JSON (NaN and infinities become null), keys in the message's order."""
    return json.dumps({"key": key, **_jsonable(msg)}, allow_nan=False, ensure_ascii=False, separators=(",", ":"))


def render_status(msg: Mapping[str, Any]) -> list[str]:
    """A status message as a short human-readable report."""
    dev = msg.get("device") or {}
    lines = [
        f"robot      {msg.get('robot_id', '?')}",
        f"state      {msg.get('state', '?')} (up {_fmt_age(msg.get('uptime_s') if protocol.is_finite_number(msg.get('uptime_s')) else None)})",
        f"version    {msg.get('version', '?')}",
        f"device     {dev.get('backend', '?')} {dev.get('name', '')}".rstrip() + (f" ({dev['detail']})" if dev.get("detail") else ""),
    ]
    m = msg.get("map")
    if isinstance(m, Mapping):
        shape = "x".join(str(s) for s in m.get("shape", []))
        lines.append(f"map        {m.get('map_id', '?')}: {m.get('places', '?')} places, {shape}, from {m.get('source', '?')}")
    else:
        lines.append("map        none")
    r = msg.get("rates") or {}
    lines.append(
        f"rates      {_num(r.get('bins_per_s'), '.2f')} bins/s, {_num(r.get('input_events_per_s'), '.0f')} events/s, "
        f"{_num(r.get('output_spikes_per_s'), '.0f')} spikes/s"
    )
    c = msg.get("counters") or {}
    lines.append("counters   " + ", ".join(f"{k} {v}" for k, v in c.items()))
    lines.append(f"last error {msg.get('last_error') or '-'}")
    if isinstance(msg.get("ros"), Mapping):  # the ROS 2 output (lensd.ros)
        from lensd.ros import status_text

        lines.append(f"ros 2      {status_text(msg['ros'])}")
    return lines


# --- command line -----------------------------------------------------------------------


def add_arguments(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register ``watch`` and ``status`` on the CLI's subparsers; each sets
    ``func`` (watch_main / status_main) to be called with the parsed args."""
    w = subparsers.add_parser(
        "watch",
        help="show the place estimates of one robot or all, live",
        description="Live table of each robot's place, score, pose, power and map; --json streams messages.",
    )
    w.add_argument("robot", nargs="?", default="all", help="robot id, or 'all' (default)")
    _bus_arguments(w)
    w.add_argument("--json", action="store_true", help="one JSON line per message instead of the table")
    w.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    w.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    w.set_defaults(func=watch_main)

    s = subparsers.add_parser(
        "status",
        help="ask a robot for its status once (exit 1 if no reply)",
        description="Query <prefix>/<robot>/status and print it.",
    )
    s.add_argument("robot", help="robot id, or 'all'")
    _bus_arguments(s)
    s.add_argument("--json", action="store_true", help="print the status message as JSON")
    s.add_argument("--timeout", type=float, default=3.0, metavar="S", help="seconds to wait for replies (default 3)")
    s.set_defaults(func=status_main)


def _bus_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect", action="append", default=None, metavar="ENDPOINT",
        help=f"zenoh endpoint to connect to, repeatable (default {DEFAULT_LISTEN}, the daemon's default)",
    )
    p.add_argument("--scout", action="store_true", help="find robots by multicast scouting (peer mode) instead")
    p.add_argument("--prefix", default="lensd", help="key prefix (default lensd)")


def client_config(args: argparse.Namespace) -> ZenohConfig:
    """Client mode to the given endpoints (default: the local daemon), or a
    non-listening peer with multicast scouting for ``--scout``."""
    connect = tuple(args.connect or ())
    for ep in connect:
        problem = endpoint_problem(ep)
        if problem:
            raise ConfigError(f"--connect {ep!r} {problem}", key="--connect", value=ep)
    if getattr(args, "scout", False):
        return ZenohConfig(mode="peer", listen=(), connect=connect, scouting=True, key_prefix=args.prefix)
    return ZenohConfig(mode="client", listen=(), connect=connect or (DEFAULT_LISTEN,), scouting=False, gossip=False, key_prefix=args.prefix)


def _robot_selector(robot: str) -> str:
    return "*" if robot == "all" else robot


def _open_client(args: argparse.Namespace, command: str, err: TextIO) -> Any:
    from lensd.bus import Bus, BusError
    from lensd.log import configure_logging

    # stdout carries the table or the JSON stream: our own logs go to stderr.
    configure_logging("warning", "auto", stream=sys.stderr)
    try:
        zcfg = client_config(args)
        return Bus.open(zcfg, None, args.prefix)
    except (ConfigError, BusError) as exc:
        where = ", ".join(args.connect or ()) or ("multicast scouting" if args.scout else DEFAULT_LISTEN)
        print(f"lensd {command}: cannot reach {where}: {exc}", file=err)
        return None


def watch_main(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run ``lensd watch``; returns the exit status."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    if args.robot != "all" and robot_id_problem(args.robot):
        print(f"lensd watch: robot id {args.robot!r} {robot_id_problem(args.robot)}", file=err)
        return 2
    bus = _open_client(args, "watch", err)
    if bus is None:
        return EXIT_NO_REPLY
    events: queue.Queue[tuple[Any, ...]] = queue.Queue()
    sel = _robot_selector(args.robot)
    prefix = args.prefix
    try:
        bus.subscribe(f"{prefix}/{sel}/**", lambda r: events.put(("sample", r)))
        bus.subscribe_liveliness(f"{prefix}/{sel}/{protocol.KEY_ALIVE}", lambda k, a: events.put(("alive", k, a)))
        for reply in bus.get(f"{prefix}/{sel}/*", timeout=2.0):
            if reply.ok and reply.key:
                events.put(("reply", reply))
        return _watch_loop(args, events, out, err)
    except KeyboardInterrupt:
        return EXIT_OK
    except BrokenPipeError:  # lensd watch --json | head
        _silence(out)
        return EXIT_OK
    finally:
        bus.close()


def _watch_loop(args: argparse.Namespace, events: queue.Queue[tuple[Any, ...]], out: TextIO, err: TextIO) -> int:
    state = WatchState(prefix=args.prefix)
    start = time.monotonic()
    deadline = start + args.duration if args.duration is not None else None
    tty = _isatty(out)
    next_draw = start
    title = f"lensd watch {args.robot} ({', '.join(args.connect or ()) or ('scouting' if args.scout else DEFAULT_LISTEN)})"
    while True:
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            break
        if args.count is not None and state.messages >= args.count:
            break
        if not args.json and now >= next_draw:
            _draw(render_table(state, now, title=title + time.strftime("  %H:%M:%S")), out, tty)
            next_draw = now + 1.0
        wait = 1.0 if args.json else max(0.0, next_draw - now)
        if deadline is not None:
            wait = min(wait, max(0.0, deadline - now))
        try:
            ev = events.get(timeout=wait)
        except queue.Empty:
            continue
        _handle(ev, state, args, out, err)
    if not args.json:
        _draw(render_table(state, time.monotonic(), title=title + time.strftime("  %H:%M:%S")), out, tty)
    return EXIT_OK


def _handle(ev: tuple[Any, ...], state: WatchState, args: argparse.Namespace, out: TextIO, err: TextIO) -> None:
    now = time.monotonic()
    if ev[0] == "alive":
        _, key, alive = ev
        state.on_liveliness(key, alive, now)
        if args.json:
            print(json.dumps({"key": key, "alive": alive}, separators=(",", ":")), file=out, flush=True)
        return
    item = ev[1]
    if getattr(item, "kind", "put") == "delete":
        return
    try:
        msg = item.decode()
    except protocol.ProtocolError as exc:
        state.on_bad(item.key)
        if args.json:
            print(f"lensd watch: bad message on {item.key}: {exc}", file=err, flush=True)
        return
    if args.count is not None and state.messages >= args.count:
        return
    fresh = state.on_message(item.key, msg, now, wall_now=time.time(), from_query=ev[0] == "reply")
    if fresh and args.json:
        print(json_line(item.key, msg), file=out, flush=True)


def _draw(lines: list[str], out: TextIO, tty: bool) -> None:
    if tty:
        out.write("\x1b[H\x1b[J" + "\n".join(lines) + "\n")
    else:
        out.write("\n".join(lines) + "\n\n")
    out.flush()


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def status_main(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run ``lensd status``; 0 with at least one status, 1 with none in time."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    if args.robot != "all" and robot_id_problem(args.robot):
        print(f"lensd status: robot id {args.robot!r} {robot_id_problem(args.robot)}", file=err)
        return 2
    bus = _open_client(args, "status", err)
    if bus is None:
        return EXIT_NO_REPLY
    try:
        replies = bus.get(f"{args.prefix}/{_robot_selector(args.robot)}/{protocol.KEY_STATUS}", timeout=args.timeout)
    finally:
        bus.close()
    statuses = _statuses(replies, err)
    if not statuses:
        print(f"lensd status: no status from {args.robot} within {args.timeout:g} s", file=err)
        return EXIT_NO_REPLY
    try:
        for i, (key, msg) in enumerate(statuses):
            if args.json:
                print(json_line(key, msg), file=out)
            else:
                if i:
                    print(file=out)
                print("\n".join(render_status(msg)), file=out)
        out.flush()
    except BrokenPipeError:
        _silence(out)
    return EXIT_OK


def _silence(out: TextIO) -> None:
    """After EPIPE on stdout, point it at /dev/null so the interpreter's final flush
    does not print a second traceback."""
    if out is sys.stdout:
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        except OSError:
            pass


def _statuses(replies: Iterable[Any], err: TextIO) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for r in replies:
        if not r.ok:
            print(f"lensd status: error reply: {r.error_reason()}", file=err)
            continue
        try:
            out.append((r.key, r.decode(protocol.SCHEMA_STATUS)))
        except protocol.ProtocolError as exc:
            print(f"lensd status: bad reply on {r.key}: {exc}", file=err)
    return sorted(out, key=lambda kv: kv[0])
