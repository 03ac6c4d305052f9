"""From a drive to places: positions, place bins in time or distance, per-place count frames.

Pure functions on arrays (the CSV parser takes text), used by ``lensd train --events``,
``lensd eval --events``, ``lensd map extend`` and the daemon's teach:

* a :class:`Track` is where the robot was: ``t`` (device µs, the events' clock) and ``x, y``
  metres in a local frame — odometry as is, or GPS ``lat, lon`` projected about an origin
  (equirectangular, accurate to well under 0.1 % over the few km of a route);
* :func:`time_places` cuts a drive into fixed time bins (the paper: 1 s), and
  :func:`distance_places` into one place every D metres of travel, so the map does not
  depend on how fast the robot drove (a stop makes no places);
* :func:`place_counts` turns the front end's input events into one count vector per place,
  as events per ``bin_us`` (a place that took 2.5 s to drive through counts its events /
  2.5), which is what the device sees in one bin when it drives by;
* :func:`position_truth` is the ground truth of a query drive against a map's place
  positions, within a tolerance in metres;
* :class:`ClockAnchor` and :func:`to_device_clock` move a track logged on the wall clock
  (unix seconds: odometry, GPS, a ROS 2 bag exported to CSV) onto the events' device clock,
  with the anchor a recording's sidecar keeps (:mod:`lensd.io.recording`), and
  :func:`check_overlap` says when a track and a recording do not share any time.
"""
from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lensd.core.frontend import FrontEnd, HotPixelTracker
from lensd.errors import DataError
from lensd.io.recording import ANCHOR_FIELDS, sidecar_path

EARTH_RADIUS_M = 6_371_008.8
_T_NAMES = ("t", "time", "timestamp", "ts", "t_s")
_T_US_NAMES = ("t_us", "time_us", "timestamp_us")
_LAT_NAMES = ("lat", "latitude")
_LON_NAMES = ("lon", "lng", "long", "longitude")


class PositionsError(DataError):
    """A positions CSV or track that cannot be used (says which line and why)."""


@dataclass(frozen=True)
class Track:
    """Positions over time: ``t`` int64 µs (strictly increasing), ``xy`` (n, 2) metres.
    ``origin`` is the (lat, lon) the local frame was projected about, when it came from GPS."""

    t: np.ndarray
    xy: np.ndarray
    origin: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.int64)
        xy = np.asarray(self.xy, dtype=np.float64)
        if t.ndim != 1 or xy.shape != (len(t), 2):
            raise PositionsError(f"a track needs t (n,) and xy (n, 2), got {t.shape} and {xy.shape}")
        if len(t) < 2:
            raise PositionsError(f"a track needs at least 2 positions, got {len(t)}")
        if not np.isfinite(xy).all():
            raise PositionsError("positions contain NaN or infinity")
        if np.any(np.diff(t) <= 0):
            raise PositionsError("position times must increase strictly")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "xy", xy)

    @property
    def distance(self) -> np.ndarray:
        """Cumulative path length (m) at each fix."""
        step = np.hypot(*np.diff(self.xy, axis=0).T)
        return np.concatenate([[0.0], np.cumsum(step)])

    def at(self, t_us) -> np.ndarray:
        """Interpolated (x, y) at times ``t_us`` (held at the ends)."""
        t = np.asarray(t_us, dtype=np.float64)
        return np.stack([np.interp(t, self.t, self.xy[:, 0]), np.interp(t, self.t, self.xy[:, 1])], axis=-1)

    def distance_at(self, t_us) -> np.ndarray:
        return np.interp(np.asarray(t_us, dtype=np.float64), self.t, self.distance)

    def to_csv(self) -> str:
        """``t,x,y`` text (t in seconds), the format :func:`parse_positions` reads."""
        rows = ["t,x,y"] + [f"{t / 1e6:.6f},{x:.4f},{y:.4f}" for t, (x, y) in zip(self.t, self.xy)]
        return "\n".join(rows) + "\n"


def project(lat: np.ndarray, lon: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """(lat, lon) degrees -> (x east, y north) metres about ``origin`` (equirectangular)."""
    lat0, lon0 = origin
    x = np.radians(np.asarray(lon, dtype=np.float64) - lon0) * math.cos(math.radians(lat0)) * EARTH_RADIUS_M
    y = np.radians(np.asarray(lat, dtype=np.float64) - lat0) * EARTH_RADIUS_M
    return np.column_stack([x, y])


def parse_positions(text: str, *, origin: tuple[float, float] | None = None, where: str = "positions") -> Track:
    """A positions CSV: a header naming ``t`` (seconds on the event clock; or ``t_us``) and
    either ``x, y`` (metres) or ``lat, lon`` (degrees, projected about ``origin``, default
    the first fix). Without a header the columns are ``t, x, y``. ``#`` starts a comment.
    Rows are sorted by time; repeated times keep the first fix."""
    lines = [(i + 1, ln.split("#", 1)[0].strip()) for i, ln in enumerate(text.splitlines())]
    lines = [(n, ln) for n, ln in lines if ln]
    if not lines:
        raise PositionsError(f"{where}: no positions")
    first = [c.strip().lower() for c in next(csv.reader([lines[0][1]]))]
    t_scale = 1e6
    geo = False
    cols = (0, 1, 2)
    if any(ch.isalpha() for ch in lines[0][1].replace("e", "").replace("E", "")) or not _is_number(first[0]):
        def find(names) -> int | None:
            return next((first.index(n) for n in names if n in first), None)

        ti = find(_T_NAMES)
        if ti is None:
            ti, t_scale = find(_T_US_NAMES), 1.0
        if ti is None:
            raise PositionsError(f"{where}: line {lines[0][0]}: header has no time column (t or t_us): {lines[0][1]!r}")
        xi, yi = find(("x",)), find(("y",))
        lat, lon = find(_LAT_NAMES), find(_LON_NAMES)
        if xi is not None and yi is not None:
            cols = (ti, xi, yi)
        elif lat is not None and lon is not None:
            cols, geo = (ti, lat, lon), True
        else:
            raise PositionsError(f"{where}: line {lines[0][0]}: header needs x,y or lat,lon columns: {lines[0][1]!r}")
        lines = lines[1:]
    a = _fast_rows(lines, cols)  # numpy's C parser for plain numeric rows (a 25 MB CSV in ~1 s)
    if a is not None:
        bad = ~np.isfinite(a).all(axis=1)
        if geo:
            bad |= ~((-90 <= a[:, 1]) & (a[:, 1] <= 90) & (-180 <= a[:, 2]) & (a[:, 2] <= 180))
        bad |= a[:, 0] < 0
        if bad.any():
            lines = [lines[int(np.argmax(bad))]]  # the row-by-row check below names it
        else:
            lines = []
    rows = [] if a is None else None
    for n, ln in lines:
        f = [c.strip() for c in next(csv.reader([ln]))]
        if len(f) <= max(cols):
            raise PositionsError(f"{where}: line {n}: expected at least {max(cols) + 1} columns, got {len(f)} ({ln!r})")
        try:
            v = [float(f[c]) for c in cols]
        except ValueError:
            raise PositionsError(f"{where}: line {n}: not a number in {ln!r}") from None
        if not all(math.isfinite(x) for x in v):
            raise PositionsError(f"{where}: line {n}: NaN or infinity in {ln!r}")
        if geo and not (-90 <= v[1] <= 90 and -180 <= v[2] <= 180):
            raise PositionsError(f"{where}: line {n}: latitude/longitude out of range in {ln!r}")
        if v[0] < 0:
            raise PositionsError(f"{where}: line {n}: negative time in {ln!r}")
        if rows is not None:
            rows.append(v)
    if rows is not None:
        a = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    if len(a) < 2:
        raise PositionsError(f"{where}: need at least 2 positions, got {len(a)}")
    t = np.rint(a[:, 0] * t_scale).astype(np.int64)
    order = np.argsort(t, kind="stable")
    t, a = t[order], a[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, a = t[keep], a[keep]
    if len(t) < 2:
        raise PositionsError(f"{where}: need positions at 2 or more distinct times")
    if geo:
        org = origin if origin is not None else (float(a[0, 1]), float(a[0, 2]))
        return Track(t, project(a[:, 1], a[:, 2], org), org)
    return Track(t, a[:, 1:3], None)


def _fast_rows(lines: list[tuple[int, str]], cols: tuple[int, int, int]) -> np.ndarray | None:
    """The (t, a, b) columns of plain comma-separated numeric rows, or None when a row is
    anything else (quotes, too few columns, text): the row-by-row parser then says which."""
    if len(lines) < 64 or any('"' in ln for _, ln in lines):
        return None
    import io

    try:
        a = np.loadtxt(io.StringIO("\n".join(ln for _, ln in lines)), delimiter=",", usecols=cols, ndmin=2,
                       dtype=np.float64, comments=None)
    except (ValueError, IndexError):
        return None
    return a if a.shape == (len(lines), 3) else None


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# --- clocks ----------------------------------------------------------------------------------

#: positions whose first time is past this (2001-09-09 in unix seconds, 31 years of device
#: time) are on the wall clock: a device clock counts from when the device started
WALL_CLOCK_MIN_S = 1e9
CLOCKS = ("auto", "device", "wall")


@dataclass(frozen=True)
class ClockAnchor:
    """One instant on both clocks: wall ``wall_s`` (unix seconds) is device ``device_us``;
    the device clock runs ``rate`` device seconds per wall second (1 on a real device; a
    simulated device replayed at ``speed`` runs at that speed)."""

    wall_s: float
    device_us: int
    rate: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.wall_s) and self.wall_s > 0):
            raise PositionsError(f"clock anchor: wall time must be a positive unix time, got {self.wall_s!r}")
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise PositionsError(f"clock anchor: clock rate must be > 0, got {self.rate!r}")

    def device_us_at(self, wall_us) -> np.ndarray:
        """Device µs at wall times ``wall_us`` (µs since the unix epoch), rounded."""
        dt = np.asarray(wall_us, dtype=np.int64) - int(round(self.wall_s * 1e6))  # exact in int64
        return int(self.device_us) + np.rint(dt * self.rate).astype(np.int64)


def read_anchor(path: str | os.PathLike[str]):
    """The recording's :class:`ClockAnchor` from its sidecar; a PositionsError
    naming the file and what is missing when there is none."""
    p = sidecar_path(path)
    why = "wall-clock positions need the recording's clock anchor"
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PositionsError(f"{p}: no such file: {why} (the sidecar `lensd record` and teach write beside "
                             f"{Path(path).name}); give positions on the device clock (--positions-clock device)") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise PositionsError(f"{p}: unreadable sidecar ({e}): {why}") from None
    if not isinstance(meta, dict):
        raise PositionsError(f"{p}: the sidecar is not a JSON object: {why}")
    missing = [k for k in ANCHOR_FIELDS if k not in meta]
    if missing:
        raise PositionsError(f"{p}: the sidecar has no {' and no '.join(missing)}: {why} (the recording saw no bin?)")
    try:
        wall, dev, rate = float(meta["wall_time_s"]), int(meta["device_t_us_at_wall_time"]), float(meta.get("device_rate", 1.0))
    except (TypeError, ValueError) as e:
        raise PositionsError(f"{p}: bad clock anchor ({e}): {why}") from None
    if not (math.isfinite(wall) and wall > 0):
        raise PositionsError(f"{p}: wall_time_s {meta['wall_time_s']!r} is not a unix time: {why}")
    return ClockAnchor(wall, dev, rate)


def track_clock(track: Track, clock: str = "auto") -> str:
    """``"device"`` or ``"wall"``: ``clock`` itself, or for ``"auto"`` wall when the track's
    first time looks like unix epoch seconds (past :data:`WALL_CLOCK_MIN_S`)."""
    if clock not in CLOCKS:
        raise ValueError(f"positions clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    if clock != "auto":
        return clock
    return "wall" if track.t[0] / 1e6 > WALL_CLOCK_MIN_S else "device"


def to_device_clock(track: Track, anchor: ClockAnchor) -> Track:
    """A wall-clock track (t in µs since the unix epoch) on the device clock of ``anchor``.
    Positions and origin are unchanged; times keep their order (``rate`` > 0)."""
    t = anchor.device_us_at(track.t)
    if np.any(np.diff(t) <= 0):  # two fixes closer than the rounding at a slow rate
        keep = np.concatenate([[True], np.diff(t) > 0])
        return Track(t[keep], track.xy[keep], track.origin)
    return Track(t, track.xy, track.origin)


def _span(lo_us: int, hi_us: int) -> str:
    return f"{lo_us / 1e6:.3f}..{hi_us / 1e6:.3f} s"


def check_overlap(track: Track, t_first: int, t_last: int, *, where: str = "positions",
                  clock: str = "device", anchor: ClockAnchor | None = None) -> None:
    """PositionsError, saying both spans, unless ``track`` shares time with the events
    ``[t_first, t_last]`` (device µs). ``clock``/``anchor`` only word the message: a track
    converted from the wall clock says its wall span too."""
    if int(track.t[-1]) >= int(t_first) and int(track.t[0]) <= int(t_last):
        return
    how = "on the device clock"
    if clock == "wall" and anchor is not None:
        w0 = anchor.wall_s + (int(track.t[0]) - anchor.device_us) / 1e6 / anchor.rate
        w1 = anchor.wall_s + (int(track.t[-1]) - anchor.device_us) / 1e6 / anchor.rate
        how = f"converted from wall time {w0:.3f}..{w1:.3f} (unix s) with the recording's anchor"
    raise PositionsError(
        f"{where}: the positions ({_span(int(track.t[0]), int(track.t[-1]))} {how}) do not overlap the "
        f"recording ({_span(int(t_first), int(t_last))} device time)"
        + (": are they on the device clock? (--positions-clock wall for unix times)" if clock == "device" else
           ": were they logged during this recording?"))


# --- places ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlaceBins:
    """Places of one drive: place k covers device time ``[edges[k], edges[k+1])``;
    ``positions`` (k, 2) metres where known (else None); ``kind`` "time" or "distance"."""

    edges: np.ndarray
    positions: np.ndarray | None
    kind: str
    spacing: float  # seconds (time places) or metres (distance places)

    @property
    def n(self) -> int:
        return len(self.edges) - 1

    @property
    def durations_us(self) -> np.ndarray:
        return np.diff(self.edges)


PLACE_EVERY_S = (0.02, 3600.0)
"""Time place spacing bounds, seconds: one 20 ms chip step to an hour."""
PLACE_EVERY_M = (0.01, 100_000.0)
"""Distance place spacing bounds, metres."""


def spacing_problem(every_s: float | None = None, every_m: float | None = None) -> str | None:
    """Why a place spacing cannot make a map (checked when a teach starts, not when it
    ends), or None: both given, or one outside :data:`PLACE_EVERY_S` / :data:`PLACE_EVERY_M`."""
    if every_s is not None and every_m is not None:
        return "give a time spacing (seconds) or a distance spacing (metres), not both"
    for v, (lo, hi), unit in ((every_s, PLACE_EVERY_S, "seconds"), (every_m, PLACE_EVERY_M, "metres")):
        if v is not None and not (math.isfinite(v) and lo <= v <= hi):
            return f"place spacing must be {lo:g} to {hi:g} {unit}, got {v:g}"
    return None


def time_places(t_first: int, t_end: int, every_s: float = 1.0, track: Track | None = None,
                align_us: int = 1_000_000) -> PlaceBins:
    """Fixed time bins of ``every_s`` from ``t_first`` (floored to ``align_us``, as the
    device's bins are) to ``t_end``; a last bin less than half covered is dropped."""
    problem = spacing_problem(every_s=every_s)
    if problem:
        raise ValueError(problem)
    every = int(round(every_s * 1e6))
    t0 = (int(t_first) // align_us) * align_us
    span = max(int(t_end) - t0, 0)
    n = span // every + (1 if span % every >= every / 2 else 0)
    edges = t0 + every * np.arange(n + 1, dtype=np.int64)
    pos = track.at((edges[:-1] + edges[1:]) / 2) if (track is not None and n) else None
    return PlaceBins(edges, pos, "time", float(every_s))


def distance_places(track: Track, every_m: float, t_first: int | None = None, t_end: int | None = None) -> PlaceBins:
    """One place every ``every_m`` metres of travel along ``track`` (within the events'
    span ``[t_first, t_end)`` when given): place k covers the time the robot took from
    ``k * every_m`` to ``(k + 1) * every_m``; its position is the track's at the middle
    distance. A partial last stretch (under half of ``every_m``) is dropped."""
    problem = spacing_problem(every_m=every_m)
    if problem:
        raise ValueError(problem)
    lo = int(track.t[0]) if t_first is None else max(int(track.t[0]), int(t_first))
    hi = int(track.t[-1]) if t_end is None else min(int(track.t[-1]), int(t_end))
    if hi <= lo:
        return PlaceBins(np.array([lo], np.int64), np.zeros((0, 2)), "distance", float(every_m))
    # the track restricted to [lo, hi], its distances from lo
    inner = (track.t > lo) & (track.t < hi)
    t = np.concatenate([[lo], track.t[inner], [hi]]).astype(np.float64)
    d = track.distance_at(t)
    d -= d[0]
    total = d[-1]
    n = int(total // every_m) + (1 if total % every_m >= every_m / 2 else 0)
    if n == 0:
        return PlaceBins(np.array([lo], np.int64), np.zeros((0, 2)), "distance", float(every_m))
    levels = np.minimum(every_m * np.arange(n + 1), total)
    # first time each level is reached (d is non-decreasing; flat stretches are stops)
    idx = np.searchsorted(d, levels, side="left")
    idx = np.clip(idx, 1, len(d) - 1)
    d0, d1, t0_, t1_ = d[idx - 1], d[idx], t[idx - 1], t[idx]
    frac = np.divide(levels - d0, d1 - d0, out=np.zeros_like(levels), where=d1 > d0)
    edges = np.rint(t0_ + frac * (t1_ - t0_)).astype(np.int64)
    edges[0] = lo
    edges = np.maximum.accumulate(edges)
    mid_d = (levels[:-1] + levels[1:]) / 2 + track.distance_at(lo)
    mid_t = np.interp(mid_d, track.distance, track.t.astype(np.float64))
    return PlaceBins(edges, track.at(mid_t), "distance", float(every_m))


def front_end_events(chunks: Iterable[np.ndarray], fe: FrontEnd, *, window_us: int = 100_000,
                     t0: int | None = None) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Sensor event chunks -> the network-input events ``(t, idx)`` of the whole drive, and
    the drive's first and last event time.

    The chunks are cut into ``window_us`` windows of device time (aligned to ``t0``, default
    the first event's whole second) and each window goes through ``fe`` with the hot-pixel
    decision of a :class:`HotPixelTracker` where the front end mutes hot pixels: exactly what
    the software Speck does with its 100 ms reads, so a map sees its inputs as the device
    will. Only the selected input events are kept (about one in 160 on a 128x128 sensor with
    stride 8), so memory is a small fraction of the recording's.
    """
    tracker = HotPixelTracker(fe.sensor_size, fe.hot_pixel_hz) if fe.hot_pixel_hz else None
    ts: list[np.ndarray] = []
    ids: list[np.ndarray] = []
    first = last = None
    for win, t_end in _windows(chunks, window_us, t0):
        if first is None and len(win):
            first = int(win["t"][0])
        if len(win):
            last = int(win["t"][-1])
        if tracker is not None:
            mask = tracker.update(win, t_end=t_end)
            t, idx = fe(win, hot_mask=mask)
        else:
            t, idx = fe(win, duration_us=window_us) if len(win) else (win["t"], np.zeros(0, np.int32))
        if len(t):
            ts.append(np.asarray(t, np.int64))
            ids.append(np.asarray(idx, np.int32))
    if first is None:
        raise DataError("the recording holds no events")
    t = np.concatenate(ts) if ts else np.zeros(0, np.int64)
    idx = np.concatenate(ids) if ids else np.zeros(0, np.int32)
    return t, idx, first, last


def _windows(chunks: Iterable[np.ndarray], window_us: int, t0: int | None) -> Iterator[tuple[np.ndarray, int]]:
    """Re-cut time-sorted chunks into consecutive ``window_us`` windows (empty ones too)."""
    pending: list[np.ndarray] = []
    start = None
    for c in chunks:
        if not len(c):
            continue
        if start is None:
            start = (int(c["t"][0]) // 1_000_000) * 1_000_000 if t0 is None else int(t0)
        pending.append(c)
        buf = np.concatenate(pending) if len(pending) > 1 else pending[0]
        t = buf["t"]
        last_full = (int(t[-1]) - start) // window_us  # windows before this one are complete
        if last_full > 0:
            bounds = start + window_us * np.arange(1, last_full + 1, dtype=np.int64)
            cuts = np.searchsorted(t, bounds, side="left")
            a = 0
            for b, t_end in zip(cuts, bounds):
                yield buf[a:b], int(t_end)
                a = b
            start = int(bounds[-1])
            pending = [buf[a:]]
        else:
            pending = [buf]
    if start is not None and pending and len(pending[0]):
        buf = pending[0]
        while len(buf):
            t_end = start + window_us
            b = int(np.searchsorted(buf["t"], t_end, side="left"))
            yield buf[:b], t_end
            buf, start = buf[b:], t_end


def place_counts(t: np.ndarray, idx: np.ndarray, n_inputs: int, bins: PlaceBins, bin_us: int = 1_000_000) -> np.ndarray:
    """(places, inputs) float64: each place's input events per ``bin_us`` of its duration."""
    n = bins.n
    if n <= 0:
        return np.zeros((0, n_inputs))
    b = np.searchsorted(bins.edges, t, side="right") - 1
    keep = (b >= 0) & (b < n)
    flat = b[keep].astype(np.int64) * n_inputs + np.asarray(idx)[keep]
    counts = np.bincount(flat, minlength=n * n_inputs).reshape(n, n_inputs).astype(np.float64)
    dur = np.maximum(bins.durations_us, 1).astype(np.float64)
    return counts * (bin_us / dur)[:, None]


def auto_hot_pixel_hz(chunks: Iterable[np.ndarray], sensor_size: tuple[int, int], factor: float = 20.0) -> float | None:
    """A hot-pixel rate limit from the recording itself, or None when no pixel stands out.

    A hot pixel fires on its own, far above what the scene makes any pixel do: the limit is
    ``factor`` x the 99th percentile of the per-pixel rates of the pixels that fired,
    and it is only set when some pixel exceeds it."""
    w, h = sensor_size
    counts = np.zeros(w * h, np.int64)
    t_lo = t_hi = None
    for c in chunks:
        if not len(c):
            continue
        counts += np.bincount(c["y"].astype(np.int64) * w + c["x"], minlength=w * h)
        t_lo = int(c["t"][0]) if t_lo is None else t_lo
        t_hi = int(c["t"][-1])
    if t_lo is None:
        return None
    rates = counts / max((t_hi - t_lo) / 1e6, 1.0)
    active = rates[rates > 0]
    if active.size < 10:
        return None
    limit = factor * float(np.percentile(active, 99))
    return round(limit, 1) if (rates > limit).any() else None


def position_truth(query_xy: np.ndarray, place_xy: np.ndarray, tolerance_m: float) -> np.ndarray:
    """(queries, places) float64: 1 where the place lies within ``tolerance_m`` of the query
    position. A query farther than that from every place (off the mapped route) has no true
    place and is left out of the figures (see :mod:`lensd.core.metrics`)."""
    q = np.asarray(query_xy, dtype=np.float64)
    p = np.asarray(place_xy, dtype=np.float64)
    d = np.hypot(q[:, None, 0] - p[None, :, 0], q[:, None, 1] - p[None, :, 1])
    return (d <= tolerance_m).astype(np.float64)


def default_tolerance_m(place_xy: np.ndarray, places: int = 3) -> float:
    """``places`` x the median spacing of consecutive places: the metre reading of the
    usual ±3-place tolerance, taken from the map itself."""
    p = np.asarray(place_xy, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    step = np.hypot(*np.diff(p, axis=0).T)
    return float(places * np.median(step) + 1e-9)
