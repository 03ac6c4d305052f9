"""What ``lensd watch`` and ``lensd status`` show: the fleet seen from a terminal or a script.

Why a client in the daemon's package: an operator on a robot (or a laptop on the
fleet's network) needs "what does every robot think right now" without writing zenoh
code, and the same decoder that the daemon's tests exercise keeps the client honest.
The command line (options, opening the bus, exit codes) is in :mod:`lensd.cli.main`; this
module holds the bookkeeping, the rendering and the redraw loop.

``watch`` subscribes to ``<prefix>/<robot>/**`` and to the robots' liveliness tokens,
then asks every robot's latest messages with one ``get`` (the daemon answers with
its last place, pose, power and status at once, see lensd.bus), and redraws a table
once a second: on a terminal in the alternate screen (restored on exit, as ``top`` and
``less`` do, so frames never pile up in the scrollback), plain lines otherwise, no
curses. ``--json`` streams each message as one JSON line instead, for scripts.

The rendering functions (:func:`render_table`, :func:`json_line`,
:func:`render_status`) are pure, and :class:`WatchState` does all the bookkeeping
without touching the network, so they are tested on fake messages. Everything a
human reads goes through :func:`lensd.cli.text.printable`: names and ids come from any
publisher on the bus and must not be able to drive the terminal.
"""
from __future__ import annotations

import json
import math
import os
import queue
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, TextIO

from lensd.bus import protocol
from lensd.cli.text import printable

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
    _last_ids: dict[str, tuple[Any, Any, bool]] = field(default_factory=dict)  # (seq, stamp, from_query)

    def robot(self, robot_id: str) -> RobotView:
        view = self.robots.get(robot_id)
        if view is None:
            view = self.robots[robot_id] = RobotView(robot_id)
        return view

    def on_message(
        self, key: str, msg: Mapping[str, Any], now: float, *, wall_now: float | None = None, from_query: bool = False
    ) -> bool:
        """Record a decoded message; False if it is a duplicate of the last one on its
        key (the same message arriving both as a live sample and as a query reply), or,
        where the initial query and the subscription overlap, an older copy: a reply that
        arrives after newer live samples (a slow client or host), or a live sample older
        than the reply shown before it.

        For query replies the message may be old: its age is taken from its own
        ``stamp`` against ``wall_now`` (never negative), live samples are "now".
        """
        ident = (msg.get("seq"), msg.get("stamp"))
        last = self._last_ids.get(key)
        if last is not None:
            if last[:2] == ident:
                return False
            if (from_query or last[2]) and _not_newer(ident, last[:2]):
                return False
        self._last_ids[key] = (*ident, from_query)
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


def _not_newer(ident: tuple[Any, Any], last: tuple[Any, Any]) -> bool:
    """Neither ``seq`` nor ``stamp`` is past the last one's (both numbers): an older copy.
    A daemon that restarted counts ``seq`` from 0 again, but its stamps are newer."""
    if not all(protocol.is_finite_number(v) for v in (*ident, *last)):
        return False
    return ident[0] <= last[0] and ident[1] <= last[1]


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
    if place.get("segment") is not None:  # an atlas: the atlas-wide place and the segment
        text = f"{place.get('atlas_place', text)} s{place['segment']}"
    return f"{text} {name}" if name else text


def score_text(place: Mapping[str, Any] | None) -> str:
    """The sequence score of an ``ok`` estimate (higher is better)."""
    if not place or place.get("status") != "ok":
        return "-"
    return _num(place.get("score"), ".3f")


def margin_text(place: Mapping[str, Any] | None) -> str:
    """How far the best place's score is ahead of the best rival outside its
    neighbourhood (``lensd.place/1`` ``margin``): near 0 means an ambiguous match."""
    if not place or place.get("status") != "ok":
        return "-"
    return _num(place.get("margin"), ".3f")


def pose_text(pose: Mapping[str, Any] | None) -> str:
    """The pose and its state: ``12.4,-3.1 ±0.5`` (metres) or ``p42.3 ±1.2`` (places) while
    tracking, ``init`` while initialising, ``lost 12s`` (since the last fix) when lost."""
    if not pose:
        return "-"
    status = str(pose.get("status", "?"))
    if status == "tracking":
        pos, place = pose.get("position"), pose.get("place")
        cov = pose.get("along_covariance")
        sd = ""
        if isinstance(cov, (list, tuple)) and cov and protocol.is_finite_number(cov[0]) and cov[0] >= 0:
            sd = f" ±{math.sqrt(cov[0]):.1f}"
        if isinstance(pos, (list, tuple)) and len(pos) == 2:
            return f"{_num(pos[0], '.1f')},{_num(pos[1], '.1f')}{sd}"
        if protocol.is_finite_number(place):
            return f"p{place:.1f}{sd}"
        return "tracking"
    if status == "initialising":
        return "init"
    since = pose.get("since_fix_s")
    if status == "lost" and protocol.is_finite_number(since):
        return f"lost {since:.0f}s"
    return status


def power_text(power: Mapping[str, Any] | None) -> str:
    if not power or not protocol.is_finite_number(power.get("total_w")):
        return "-"
    return f"{power['total_w'] * 1000:.2f}"


def alive_text(view: RobotView) -> str:
    if view.alive is None:
        return "?"
    return "yes" if view.alive else "GONE"


COLUMNS = ("ROBOT", "ALIVE", "STATE", "PLACE", "SCORE", "MARGIN", "POSE", "POWER mW", "MAP", "AGE")
#: columns that shrink, in this order, when the table is wider than the terminal (ids never:
#: a user needs the whole robot id for ``lensd status ROBOT_ID`` and the whole map id)
_SHRINK = ("PLACE", "POSE", "STATE")
_MIN_WIDTH = {"PLACE": 8, "POSE": 6, "STATE": 5}
#: columns left out, in this order, when shrinking is not enough (very long ids, narrow terminals)
_DROP = ("POSE", "POWER mW", "ALIVE", "AGE", "MARGIN")
DEFAULT_WIDTH = 120


def table_rows(state: WatchState, now: float) -> list[tuple[str, ...]]:
    rows: list[tuple[str, ...]] = []
    for rid in sorted(state.robots):
        v = state.robots[rid]
        rows.append(tuple(printable(c) for c in (
            rid,
            alive_text(v),
            str(v.status.get("state", "?")) if v.status else "-",
            place_text(v.place),
            score_text(v.place),
            margin_text(v.place),
            pose_text(v.pose),
            power_text(v.power),
            v.map_id or "-",
            _fmt_age(None if v.seen is None else now - v.seen),
        )))
    return rows


def _fit_widths(widths: list[int], width: int) -> list[int | None]:
    """Shrink the shrinkable columns until the row (two spaces between columns) fits,
    then leave columns out (width None) until it does."""
    out: list[int | None] = list(widths)

    def excess() -> int:
        shown = [w for w in out if w is not None]
        return sum(shown) + 2 * (len(shown) - 1) - width

    for name in _SHRINK:
        if excess() <= 0:
            break
        i = COLUMNS.index(name)
        w = out[i] or 0
        out[i] = w - min(excess(), max(0, w - max(_MIN_WIDTH[name], len(name))))
    for name in _DROP:
        if excess() <= 0:
            break
        out[COLUMNS.index(name)] = None
    return out


def render_table(state: WatchState, now: float, *, title: str = "", width: int | None = DEFAULT_WIDTH,
                 waiting: str = "(no robot seen yet)") -> list[str]:
    """The watch screen as lines: a header, one row per robot, a footer.

    Rows fit ``width`` columns (``None``: no limit) by shortening place names, poses and
    states, then by leaving out pose, power, alive, age and margin; robot and map ids are
    never cut. ``waiting`` is the line shown when no robot
    has been seen."""
    rows = table_rows(state, now)
    widths: list[int | None] = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
                                for i, h in enumerate(COLUMNS)]
    if width is not None and rows:
        widths = _fit_widths(widths, width)  # type: ignore[arg-type]
    keep = [i for i, w in enumerate(widths) if w is not None]
    lines = []
    if title:
        lines.append(printable(title))
    lines.append("  ".join(COLUMNS[i].ljust(widths[i]) for i in keep).rstrip())  # type: ignore[arg-type]
    for r in rows:
        lines.append("  ".join(_cut(r[i], widths[i]).ljust(widths[i]) for i in keep).rstrip())  # type: ignore[arg-type]
    if not rows:
        lines.append(waiting)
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
    Strict JSON (NaN and infinities become null), keys in the message's order.
    Control characters in strings are JSON escapes (``\\u001b``), never raw."""
    return json.dumps({"key": key, **_jsonable(msg)}, allow_nan=False, ensure_ascii=False, separators=(",", ":"))


def render_status(msg: Mapping[str, Any]) -> list[str]:
    """A status message as a short human-readable report (control characters escaped)."""
    dev = msg.get("device") or {}
    if not isinstance(dev, Mapping):
        dev = {}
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
        if m.get("atlas_id"):
            lines.append(f"atlas      {m['atlas_id']}: segment {m.get('segment', '?')} of {m.get('segments', '?')} "
                         f"(atlas places {m.get('segment_first', '?')}.., {m.get('atlas_places', '?')} in all)")
    else:
        lines.append("map        none")
    r = msg.get("rates") or {}
    lines.append(
        f"rates      {_num(r.get('bins_per_s'), '.2f')} bins/s, {_num(r.get('input_events_per_s'), '.0f')} events/s, "
        f"{_num(r.get('output_spikes_per_s'), '.0f')} spikes/s"
    )
    c = msg.get("counters") or {}
    lines.append("counters   " + ", ".join(f"{k} {v}" for k, v in c.items()))
    feats = msg.get("features")
    if isinstance(feats, Mapping):  # what the daemon allows over the bus (lensd >= 0.x: always sent)
        lines.append(f"features   teach {'on' if feats.get('teach') else 'off'}, "
                     f"remote map loading {'on' if feats.get('remote_load') else 'off'}")
    trk = msg.get("track")
    if isinstance(trk, Mapping):  # only with track.enabled
        lines.append(f"pose track {trk.get('reason') or trk.get('status') or 'no bins yet'}")
    lines.append(f"last error {msg.get('last_error') or '-'}")
    tch = msg.get("teach")
    if isinstance(tch, Mapping):  # map.allow_teach, a teach under way
        lines.append("teach      " + teach_text(tch))
    if isinstance(msg.get("ros"), Mapping):  # the ROS 2 output (lensd.ros)
        from lensd.ros.formats import status_text

        lines.append(f"ros 2      {status_text(msg['ros'])}")
    return [printable(line) for line in lines]


def _mb(n: Any) -> str:
    return f"{n / 1e6:.1f} MB" if protocol.is_finite_number(n) and n >= 0 else "?"


def teach_text(t: Mapping[str, Any]) -> str:
    """A teach's state in one line: a recording's seconds, events, bytes, free space, minutes left."""
    parts = [f"{t.get('state', '?')}{' (extend)' if t.get('extend') else ''}",
             f"{_num(t.get('seconds'), '.0f')} s", f"{t.get('events', '?')} events"]
    if "bytes" in t:
        parts.append(f"{_mb(t.get('bytes'))} written")
    if "free_bytes" in t:
        parts.append(f"{_mb(t.get('free_bytes'))} free")
    if protocol.is_finite_number(t.get("minutes_left")):
        parts.append(f"~{t['minutes_left']:.0f} min left")
    for k in ("stage", "stopped", "reason"):
        if t.get(k):
            parts.append(f"{k} {t[k]}")
    return ", ".join(parts)


# --- the client's plumbing (driven by lensd.cli) ------------------------------------------


class Screen:
    """Where the table goes. On a terminal: the alternate screen, the cursor hidden, each
    frame drawn over the last; :meth:`close` restores the terminal (call it in a
    ``finally``: on Ctrl-C and SIGTERM too) and prints the last frame once on the normal
    screen. Elsewhere (a pipe, a file): each frame as plain lines, a blank line between."""

    ENTER = "\x1b[?1049h\x1b[?25l"  # alternate screen, cursor off
    LEAVE = "\x1b[?25h\x1b[?1049l"  # cursor on, normal screen

    def __init__(self, out: TextIO, tty: bool | None = None):
        self.out = out
        self.tty = isatty(out) if tty is None else tty
        self.active = False
        self.last: list[str] = []

    def width(self) -> int | None:
        if not self.tty:
            return DEFAULT_WIDTH
        try:
            return os.get_terminal_size(self.out.fileno()).columns
        except (AttributeError, ValueError, OSError):
            return DEFAULT_WIDTH

    def draw(self, lines: list[str]) -> None:
        self.last = lines
        if self.tty:
            if not self.active:
                self.out.write(self.ENTER)
                self.active = True
            # home, then each line erased to its end, then everything below erased
            self.out.write("\x1b[H" + "".join(line + "\x1b[K\n" for line in lines) + "\x1b[J")
        else:
            self.out.write("\n".join(lines) + "\n\n")
        self.out.flush()

    def close(self) -> None:
        if self.active:
            self.active = False
            try:
                self.out.write(self.LEAVE + "\n".join(self.last) + "\n")
                self.out.flush()
            except (OSError, ValueError):
                pass


def drain(events: queue.Queue, handle) -> None:
    """Hand every event already queued to ``handle`` (before a frame is drawn, so the
    first frame shows what the initial query brought, not "no robot seen yet")."""
    while True:
        try:
            ev = events.get_nowait()
        except queue.Empty:
            return
        handle(ev)


def watch_loop(events: queue.Queue, state: WatchState, *, as_json: bool, count: int | None,
               duration: float | None, title: str, out: TextIO, err: TextIO, screen: Screen | None = None) -> None:
    """Handle events until ``count`` messages or ``duration`` seconds (or forever),
    redrawing the table once a second unless ``as_json``."""
    start = time.monotonic()
    deadline = start + duration if duration is not None else None
    screen = screen or Screen(out)
    waiting = "(no robot seen yet)"

    def handle(ev: tuple[Any, ...]) -> None:
        handle_event(ev, state, as_json=as_json, count=count, out=out, err=err)

    def frame() -> list[str]:
        return render_table(state, time.monotonic(), title=title + time.strftime("  %H:%M:%S"),
                            width=screen.width(), waiting=waiting)

    drain(events, handle)
    next_draw = start
    while True:
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            break
        if count is not None and state.messages >= count:
            break
        if not as_json and now >= next_draw:
            drain(events, handle)
            screen.draw(frame())
            next_draw = now + 1.0
        wait = 1.0 if as_json else max(0.0, next_draw - now)
        if deadline is not None:
            wait = min(wait, max(0.0, deadline - now))
        try:
            ev = events.get(timeout=wait)
        except queue.Empty:
            continue
        handle(ev)
    if not as_json:
        drain(events, handle)
        screen.draw(frame())


def handle_event(ev: tuple[Any, ...], state: WatchState, *, as_json: bool, count: int | None,
                 out: TextIO, err: TextIO) -> None:
    now = time.monotonic()
    if ev[0] == "alive":
        _, key, alive = ev
        state.on_liveliness(key, alive, now)
        if as_json:  # a line of the stream like any other: --count counts it
            if count is not None and state.messages >= count:
                return
            print(json.dumps({"key": key, "alive": alive}, separators=(",", ":")), file=out, flush=True)
            state.messages += 1
        return
    item = ev[1]
    if getattr(item, "kind", "put") == "delete":
        return
    try:
        msg = item.decode()
    except protocol.ProtocolError as exc:
        state.on_bad(item.key)
        if as_json:
            print(printable(f"lensd watch: bad message on {item.key}: {exc}"), file=err, flush=True)
        return
    if count is not None and state.messages >= count:
        return
    fresh = state.on_message(item.key, msg, now, wall_now=time.time(), from_query=ev[0] == "reply")
    if fresh and as_json:
        print(json_line(item.key, msg), file=out, flush=True)


def isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def silence(out: TextIO) -> None:
    """After EPIPE on stdout, point it at /dev/null so the interpreter's final flush
    does not print a second traceback."""
    if out is sys.stdout:
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        except OSError:
            pass


def statuses(replies: Iterable[Any], err: TextIO) -> list[tuple[str, dict[str, Any]]]:
    """The decodable status replies, sorted by key; the others named on ``err``."""
    out = []
    for r in replies:
        if not r.ok:
            print(printable(f"lensd status: error reply: {r.error_reason()}"), file=err)
            continue
        try:
            out.append((r.key, r.decode(protocol.SCHEMA_STATUS)))
        except protocol.ProtocolError as exc:
            print(printable(f"lensd status: bad reply on {r.key}: {exc}"), file=err)
    return sorted(out, key=lambda kv: kv[0])
