"""Address events in memory: one structured array type, its checks and time slicing.

Every event source in lensd (a Speck devkit, a recording, the synthetic route) ends up
as one structured array of :data:`EVENT_DTYPE`, sorted by time, so the rest of the daemon
never has to ask where events came from. Files are :mod:`lensd.io.eventfiles`; what the
Speck's DVS layer makes of sensor events is :mod:`lensd.core.frontend`.

Conventions
-----------
* ``t`` is in microseconds (int64), ``x`` is the column (0 = left), ``y`` the row
  (0 = top, as the sensor reads out), ``p`` is polarity 1 = ON (brighter), 0 = OFF.
* Sizes are ``(width, height)``, i.e. ``(x, y)``, like :class:`lensd.core.frontend.Preprocessing`.
  Frames are ``(n_bins, height, width)`` arrays, so ``frame[b, y, x]``.
* Input neuron indices are row-major over the selected grid: ``idx = y_sel * W_in + x_sel``,
  which is also ``frames(...).reshape(n_bins, -1)``'s column order.
"""
from __future__ import annotations

import bisect
from collections.abc import Iterator

import numpy as np

from lensd.errors import DataError

EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])

# Field names other tools use for the same thing (tonic: t/x/y/p; some exports: ts,
# timestamp; AEDAT4 via the 'aedat' package: on).
FIELD_ALIASES: dict[str, tuple[str, ...]] = {
    "t": ("t", "ts", "timestamp", "timestamps", "time"),
    "x": ("x",),
    "y": ("y",),
    "p": ("p", "polarity", "pol", "on"),
}
_U16_MAX = np.iinfo(np.uint16).max
_T_MAX = np.iinfo(np.int64).max

class EventError(DataError):
    """Events that cannot be used: a bad file, a bad array, or events off the sensor."""


class EventOrderError(EventError):
    """A file too far out of time order to stream (it can still be sorted in memory)."""


# ----------------------------------------------------------------------------------------
# Construction and validation
# ----------------------------------------------------------------------------------------


def empty_events() -> np.ndarray:
    """A zero-length event array (so callers never special-case 'no events')."""
    return np.zeros(0, dtype=EVENT_DTYPE)


def _time_to_us(t: np.ndarray, where: str) -> np.ndarray:
    """Integer microseconds; float timestamps are taken as seconds (documented choice).

    Integer stamps are what every Speck/tonic/AEDAT path produces; a float column almost
    always comes from a script that wrote seconds, so seconds it is.
    """
    t = np.asarray(t)
    if t.dtype == np.bool_ or t.dtype.kind not in "iuf":
        raise EventError(f"{where}: time must be numeric, got dtype {t.dtype}")
    if t.dtype.kind == "f":
        if not np.all(np.isfinite(t)):
            raise EventError(f"{where}: time contains NaN or infinity")
        with np.errstate(over="ignore"):  # past ~1.8e302 s it is inf: refused as out of range below
            us = np.rint(t.astype(np.float64) * 1e6)
        if us.size and (us.min() < 0):
            raise EventError(f"{where}: negative time ({float(t.min())} s)")
        if us.size and us.max() >= 2.0**63:
            raise EventError(f"{where}: time out of range")
        return us.astype(np.int64)
    if t.dtype.kind == "u" and t.size and t.max() > _T_MAX:
        raise EventError(f"{where}: time out of int64 range")
    out = t.astype(np.int64, copy=False)
    if out.size and out.min() < 0:
        raise EventError(f"{where}: negative time ({int(out.min())} us)")
    return out


def _coord(c: np.ndarray, name: str, where: str, limit: int | None) -> np.ndarray:
    c = np.asarray(c)
    if c.dtype.kind not in "biu" and not (c.dtype.kind == "f" and np.all(c == np.rint(c))):
        raise EventError(f"{where}: {name} must be integer, got dtype {c.dtype}")
    if c.size:
        lo, hi = c.min(), c.max()
        if lo < 0:
            raise EventError(f"{where}: negative {name} coordinate ({lo})")
        bound = _U16_MAX if limit is None else limit - 1
        if hi > bound:
            n_bad = int(np.count_nonzero(c > bound))
            what = f"sensor {name}-size {limit}" if limit is not None else "uint16 range"
            raise EventError(f"{where}: {n_bad} events with {name} beyond {what} (max {hi})")
    return c.astype(np.uint16)


def _polarity(p: np.ndarray, where: str) -> np.ndarray:
    """0/1 polarity; -1/+1 and booleans are accepted (p > 0 means ON)."""
    p = np.asarray(p)
    if p.dtype.kind not in "biuf":
        raise EventError(f"{where}: polarity must be numeric, got dtype {p.dtype}")
    if p.size and (p.min() < -1 or p.max() > 1 or (p.dtype.kind == "f" and np.any(p != np.rint(p)))):
        raise EventError(f"{where}: polarity must be 0/1 (or -1/+1), got values {p.min()}..{p.max()}")
    return (p > 0).astype(np.uint8)


def find_field(names, canonical: str) -> str | None:
    lowered = {n.lower(): n for n in names}
    for alias in FIELD_ALIASES[canonical]:
        if alias in lowered:
            return lowered[alias]
    return None


def from_columns(t, x, y, p, where: str, sensor_size) -> np.ndarray:
    """Four columns -> a validated EVENT_DTYPE array in the given (file) order."""
    arrays = [np.asarray(a) for a in (t, x, y, p)]
    for name, a in zip("txyp", arrays):
        if a.ndim != 1:
            raise EventError(f"{where}: field {name} must be 1-D, got shape {a.shape}")
    n = arrays[0].shape[0]
    if any(a.shape[0] != n for a in arrays):
        raise EventError(f"{where}: fields have different lengths {[a.shape[0] for a in arrays]}")
    w, h = (None, None) if sensor_size is None else sensor_size
    ev = np.empty(n, dtype=EVENT_DTYPE)
    ev["t"] = _time_to_us(arrays[0], where)
    ev["x"] = _coord(arrays[1], "x", where, w)
    ev["y"] = _coord(arrays[2], "y", where, h)
    ev["p"] = _polarity(arrays[3], where)
    return ev


def _assemble(t, x, y, p, where: str, sensor_size: tuple[int, int] | None) -> np.ndarray:
    return sort_events(from_columns(t, x, y, p, where, sensor_size))


def is_sorted(ev: np.ndarray) -> bool:
    """True when timestamps are non-decreasing."""
    t = ev["t"]
    return bool(t.size < 2 or np.all(t[1:] >= t[:-1]))


def sort_events(ev: np.ndarray) -> np.ndarray:
    """Sort stably by time (returns ``ev`` itself when already sorted).

    Stable so that simultaneous events keep the order the sensor produced them in.
    """
    if is_sorted(ev):
        return ev
    return ev[np.argsort(ev["t"], kind="stable")]


def make_events(t, x, y, p, *, sensor_size: tuple[int, int] | None = None) -> np.ndarray:
    """Build a validated, time-sorted :data:`EVENT_DTYPE` array from four columns."""
    return _assemble(t, x, y, p, "events", sensor_size)


def validate(ev: np.ndarray, *, sensor_size: tuple[int, int] | None = None, where: str = "events") -> np.ndarray:
    """Check dtype, ordering and (optionally) sensor bounds; returns ``ev`` unchanged."""
    if not isinstance(ev, np.ndarray) or ev.dtype != EVENT_DTYPE:
        dt = getattr(ev, "dtype", type(ev).__name__)
        raise EventError(f"{where}: expected an array of EVENT_DTYPE, got {dt}")
    if ev.ndim != 1:
        raise EventError(f"{where}: expected a 1-D event array, got shape {ev.shape}")
    if not is_sorted(ev):
        raise EventError(f"{where}: events are not sorted by time")
    if ev.size and ev["t"][0] < 0:
        raise EventError(f"{where}: negative time ({int(ev['t'][0])} us)")
    if sensor_size is not None and ev.size:
        w, h = sensor_size
        if ev["x"].max() >= w or ev["y"].max() >= h:
            raise EventError(f"{where}: events beyond sensor size {sensor_size}")
    if ev.size and ev["p"].max() > 1:
        raise EventError(f"{where}: polarity must be 0/1")
    return ev


def _t_index(t: np.ndarray, value: int) -> int:
    # bisect on the (strided) field view is O(log n); np.searchsorted would first copy
    # the non-contiguous column, O(n) per call.
    return bisect.bisect_left(t, value)


def slice_time(ev: np.ndarray, t0: int, t1: int) -> np.ndarray:
    """The events with ``t0 <= t < t1`` (a view, no copy)."""
    t = ev["t"]
    return ev[_t_index(t, t0) : _t_index(t, t1)]


def concatenate(*evs: np.ndarray) -> np.ndarray:
    """Merge event arrays into one sorted array (stable: ties keep argument order)."""
    if not evs:
        return empty_events()
    for i, e in enumerate(evs):
        if e.dtype != EVENT_DTYPE:
            raise EventError(f"concatenate: argument {i} is not EVENT_DTYPE ({e.dtype})")
    return sort_events(np.concatenate(evs))


def iter_chunks(ev: np.ndarray, chunk_us: int, *, t0: int | None = None) -> Iterator[np.ndarray]:
    """Yield consecutive views ``[t0 + k*chunk_us, t0 + (k+1)*chunk_us)`` up to the last event.

    Empty chunks are yielded too, so the k-th chunk always covers the k-th interval.
    """
    if chunk_us <= 0:
        raise ValueError("chunk_us must be positive")
    if ev.size == 0:
        return
    start = int(ev["t"][0]) if t0 is None else int(t0)
    n = (int(ev["t"][-1]) - start) // chunk_us + 1
    edges = np.searchsorted(ev["t"], start + chunk_us * np.arange(n + 1, dtype=np.int64))
    lo = _t_index(ev["t"], start)
    edges[0] = lo
    for a, b in zip(edges[:-1], edges[1:]):
        yield ev[a:b]


