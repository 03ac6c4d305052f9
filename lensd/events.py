"""Address events: one in-memory representation, its files, and the Speck DVS front end.

Every event source in lensd (a Speck devkit, a recording, the synthetic route) ends up
as one structured array of :data:`EVENT_DTYPE`, sorted by time, so the rest of the daemon
never has to ask where events came from.  The front end then turns sensor events into
network-input events exactly the way the Speck2f's DVS layer does before the first
convolutional core sees them.

Conventions
-----------
* ``t`` is in microseconds (int64), ``x`` is the column (0 = left), ``y`` the row
  (0 = top, as the sensor reads out), ``p`` is polarity 1 = ON (brighter), 0 = OFF.
* Sizes are ``(width, height)``, i.e. ``(x, y)``, like :class:`lensd.mapfile.Preprocessing`.
  Frames are ``(n_bins, height, width)`` arrays, so ``frame[b, y, x]``.
* Input neuron indices are row-major over the selected grid: ``idx = y_sel * W_in + x_sel``,
  which is also ``frames(...).reshape(n_bins, -1)``'s column order.
"""
from __future__ import annotations

from lensd.errors import DataError

import bisect
import csv
import io
import math
import os
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - import only for type hints
    from lensd.mapfile import Preprocessing

EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])

# Field names other tools use for the same thing (tonic: t/x/y/p; some exports: ts,
# timestamp; AEDAT4 via the 'aedat' package: on).
_ALIASES: dict[str, tuple[str, ...]] = {
    "t": ("t", "ts", "timestamp", "timestamps", "time"),
    "x": ("x",),
    "y": ("y",),
    "p": ("p", "polarity", "pol", "on"),
}
_U16_MAX = np.iinfo(np.uint16).max
_T_MAX = np.iinfo(np.int64).max

PathLike = str | os.PathLike[str]


class EventError(DataError):
    """Events that cannot be used: a bad file, a bad array, or events off the sensor."""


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


def _assemble(t, x, y, p, where: str, sensor_size: tuple[int, int] | None) -> np.ndarray:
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
    return sort_events(ev)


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


# ----------------------------------------------------------------------------------------
# Readers and writers
# ----------------------------------------------------------------------------------------


def _find_field(names, canonical: str) -> str | None:
    lowered = {n.lower(): n for n in names}
    for alias in _ALIASES[canonical]:
        if alias in lowered:
            return lowered[alias]
    return None


def _from_structured(a: np.ndarray, where: str, sensor_size) -> np.ndarray:
    if a.dtype.names is None:
        raise EventError(
            f"{where}: expected a structured array with fields t, x, y, p; "
            f"got a plain {a.dtype} array of shape {a.shape}"
        )
    if a.ndim != 1:
        raise EventError(f"{where}: expected a 1-D event array, got shape {a.shape}")
    cols = []
    for c in "txyp":
        name = _find_field(a.dtype.names, c)
        if name is None:
            raise EventError(f"{where}: missing field '{c}' (have {', '.join(a.dtype.names)})")
        cols.append(a[name])
    return _assemble(*cols, where, sensor_size)


def _read_npy(path: Path, sensor_size) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as e:  # pickled object arrays, bad header
        raise EventError(f"{path}: not a plain .npy array ({e})") from e
    except (OSError, EOFError) as e:
        raise EventError(f"{path}: truncated or unreadable .npy file ({e})") from e
    return _from_structured(a, str(path), sensor_size)


def _read_npz(path: Path, sensor_size) -> np.ndarray:
    where = str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = list(z.keys())
            if "events" in keys:
                return _from_structured(z["events"], f"{where}[events]", sensor_size)
            cols = []
            for c in "txyp":
                name = _find_field(keys, c)
                if name is None:
                    raise EventError(
                        f"{where}: no 'events' array and no '{c}' array (keys: {', '.join(keys) or 'none'})"
                    )
                cols.append(z[name])
            return _assemble(*cols, where, sensor_size)
    except EventError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as e:
        raise EventError(f"{where}: truncated or corrupt .npz file ({type(e).__name__}: {e})") from e


def _read_csv(path: Path, sensor_size) -> np.ndarray:
    where = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise EventError(f"{where}: not a UTF-8 text file ({e})") from e
    except OSError as e:
        raise EventError(f"{where}: cannot read ({e})") from e
    lines = text.splitlines()
    first = next((i for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")), None)
    if first is None:
        return empty_events()
    order = [0, 1, 2, 3]
    body_start = first
    head = [h.strip().lower() for h in lines[first].split(",")]
    if any(ch.isalpha() for ch in lines[first]):
        # A header: columns may be in any order, named with the usual aliases.
        order = []
        for c in "txyp":
            name = _find_field(head, c)
            if name is None:
                raise EventError(f"{where}: line {first + 1}: header has no '{c}' column ({lines[first].strip()})")
            order.append(head.index(name))
        body_start = first + 1
    n_cols = max(order) + 1
    body = "\n".join(lines[body_start:])
    if not any(ln.split("#", 1)[0].strip() for ln in lines[body_start:]):
        return empty_events()
    try:
        with np.errstate(all="raise"):
            data = np.loadtxt(io.StringIO(body), delimiter=",", dtype=np.int64, ndmin=2, comments="#")
    except ValueError:
        _raise_bad_csv_line(where, lines, body_start, n_cols)
        raise  # pragma: no cover - _raise_bad_csv_line always raises
    if data.size == 0:
        return empty_events()
    if data.shape[1] < n_cols:
        raise EventError(f"{where}: expected at least {n_cols} columns, got {data.shape[1]}")
    return _assemble(*(data[:, j] for j in order), where, sensor_size)


def _raise_bad_csv_line(where: str, lines: list[str], start: int, n_cols: int) -> None:
    """Find the first unparsable line (only on the error path) and name it."""
    width = None
    for i in range(start, len(lines)):
        ln = lines[i].split("#", 1)[0].strip()
        if not ln:
            continue
        fields = [f.strip() for f in next(csv.reader([ln]))]
        if width is None:
            width = len(fields)
        if len(fields) != width or len(fields) < n_cols:
            raise EventError(f"{where}: line {i + 1}: expected {width} integer columns, got {len(fields)} ({ln!r})")
        for f in fields:
            try:
                int(f)
            except ValueError:
                raise EventError(f"{where}: line {i + 1}: not an integer: {f!r}") from None
    raise EventError(f"{where}: malformed CSV")


def _read_aedat4(path: Path, sensor_size) -> np.ndarray:
    try:
        import aedat  # type: ignore[import-not-found]
    except ImportError:
        raise EventError("reading AEDAT4 needs the 'aedat' package: pip install lensd[aedat]") from None
    where = str(path)
    try:
        decoder = aedat.Decoder(path)
        streams = decoder.id_to_stream()
        event_ids = [k for k, s in streams.items() if s.get("type") == "events"]
        if not event_ids:
            raise EventError(f"{where}: no event stream in file")
        sid = event_ids[0]
        if sensor_size is None and "width" in streams[sid]:
            sensor_size = (int(streams[sid]["width"]), int(streams[sid]["height"]))
        packets = [pk["events"] for pk in decoder if pk.get("stream_id") == sid and "events" in pk]
    except EventError:
        raise
    except Exception as e:  # the Rust decoder raises its own error types
        raise EventError(f"{where}: cannot decode AEDAT4 ({type(e).__name__}: {e})") from e
    if not packets:
        return empty_events()
    return _from_structured(np.concatenate(packets), where, sensor_size)


_READERS = {".npy": _read_npy, ".npz": _read_npz, ".csv": _read_csv, ".aedat4": _read_aedat4}


def read_events(path: PathLike, *, sensor_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an event file (.npy, .npz, .csv, .aedat4) into a sorted EVENT_DTYPE array.

    Out-of-order events are sorted (stably) rather than rejected: merged USB packets are
    routinely a few microseconds out of order, and nothing downstream cares who sorted.
    Anything else wrong (missing field, negative time, coordinates beyond ``sensor_size``,
    a truncated file, a bad CSV line) raises :class:`EventError` naming the file.
    """
    p = Path(path)
    reader = _READERS.get(p.suffix.lower())
    if reader is None:
        raise EventError(f"{p}: unknown event file type '{p.suffix}' (know {', '.join(_READERS)})")
    if not p.is_file():
        raise EventError(f"{p}: no such file")
    return reader(p, sensor_size)


from lensd.fileio import atomic_write as _atomic_write  # noqa: E402  (one writer for all files)


def write_events_npz(path: PathLike, ev: np.ndarray) -> None:
    """Write events as a compressed .npz with one key, ``events`` (atomic)."""
    validate(ev)
    _atomic_write(Path(path), lambda f: np.savez_compressed(f, events=ev))


def write_events_csv(path: PathLike, ev: np.ndarray, *, header: bool = True) -> None:
    """Write events as ``t,x,y,p`` integer CSV (atomic)."""
    validate(ev)
    cols = np.column_stack([ev["t"], ev["x"].astype(np.int64), ev["y"].astype(np.int64), ev["p"].astype(np.int64)])

    def write(f) -> None:
        if header:
            f.write(b"t,x,y,p\n")
        np.savetxt(f, cols, fmt="%d", delimiter=",")

    _atomic_write(Path(path), write)


# ----------------------------------------------------------------------------------------
# The front end, stage by stage (reference implementation, one copy per stage)
# ----------------------------------------------------------------------------------------

DEFAULT_HOT_WINDOW_US = 1_000_000


def _pixel_counts(ev: np.ndarray, sensor_size: tuple[int, int]) -> np.ndarray:
    w, h = sensor_size
    flat = ev["y"].astype(np.int32) * w + ev["x"]
    return np.bincount(flat, minlength=w * h).reshape(h, w)


def hot_pixel_mask(
    ev: np.ndarray, sensor_size: tuple[int, int], max_hz: float, *, duration_us: int | None = None
) -> np.ndarray:
    """(height, width) bool, True where a pixel's rate over ``ev`` exceeds ``max_hz``.

    The rate is count / duration; the duration defaults to the span of ``ev`` but never
    less than one second, so a short chunk under- rather than over-estimates rates and a
    handful of events in a millisecond does not mute the whole sensor.
    """
    if duration_us is None:
        span = int(ev["t"][-1] - ev["t"][0]) if ev.size else 0
        duration_us = max(span, DEFAULT_HOT_WINDOW_US)
    counts = _pixel_counts(ev, sensor_size)
    return counts > max_hz * (duration_us / 1e6)


def filter_hot_pixels(
    ev: np.ndarray, sensor_size: tuple[int, int], max_hz: float | None, *, duration_us: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Drop every event of a hot pixel; returns (kept events, hot mask (height, width))."""
    w, h = sensor_size
    if max_hz is None:
        return ev, np.zeros((h, w), dtype=bool)
    mask = hot_pixel_mask(ev, sensor_size, max_hz, duration_us=duration_us)
    keep = ~mask[ev["y"], ev["x"]]
    return ev[keep], mask


def merge_polarity(ev: np.ndarray) -> np.ndarray:
    """All events as polarity 0 (the LENS input layer does not distinguish ON/OFF)."""
    out = ev.copy()
    out["p"] = 0
    return out


def crop_roi(ev: np.ndarray, origin: tuple[int, int], cut: tuple[int, int]) -> np.ndarray:
    """Keep ``origin <= (x, y) <= cut`` (both inclusive, as the chip's cut registers) and
    shift so the origin becomes (0, 0)."""
    (x0, y0), (x1, y1) = origin, cut
    x, y = ev["x"], ev["y"]
    keep = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    out = ev[keep]
    out["x"] -= x0
    out["y"] -= y0
    return out


def default_pixel(stride: int) -> tuple[int, int]:
    """LENS's choice of the one live pixel inside each stride x stride block: (k/2-1, k/2-1)."""
    c = max(stride // 2 - 1, 0)
    return (c, c)


def select_stride(
    ev: np.ndarray, stride: int, pixel: tuple[int, int] | None = None, *, roi_size: tuple[int, int] | None = None
) -> np.ndarray:
    """Keep only events at ``(x % k, y % k) == pixel`` and map them to ``(x // k, y // k)``.

    This is what a k x k, stride-k convolution with a single non-zero weight does; LENS
    uses it to subsample the DVS to the network's input grid with no arithmetic.  With
    ``roi_size`` given, blocks cut by its right/bottom edge are dropped (the grid floors).
    """
    px, py = default_pixel(stride) if pixel is None else pixel
    x, y = ev["x"], ev["y"]
    keep = (x % stride == px) & (y % stride == py)
    if roi_size is not None:
        keep &= (x < roi_size[0] // stride * stride) & (y < roi_size[1] // stride * stride)
    out = ev[keep]
    out["x"] //= stride
    out["y"] //= stride
    return out


def input_index(ev: np.ndarray, input_width: int) -> np.ndarray:
    """Row-major input neuron index ``y * input_width + x`` (int32)."""
    return ev["y"].astype(np.int32) * input_width + ev["x"]


# ----------------------------------------------------------------------------------------
# The fused front end
# ----------------------------------------------------------------------------------------


def _bin_counts(t: np.ndarray, idx: np.ndarray, n_cells: int, bin_us: int, t0: int | None, n_bins: int | None):
    if bin_us <= 0:
        raise ValueError("bin_us must be positive")
    if t0 is None:
        t0 = int(t[0]) if t.size else 0
    if n_bins is None:
        n_bins = (int(t[-1]) - t0) // bin_us + 1 if t.size and t[-1] >= t0 else 0
    b = (t - t0) // bin_us
    keep = (b >= 0) & (b < n_bins)
    if not keep.all():
        b, idx = b[keep], idx[keep]
    flat = b * n_cells + idx
    counts = np.bincount(flat, minlength=n_bins * n_cells)
    return counts.astype(np.int32).reshape(n_bins, n_cells)


def count_frames_full(
    ev: np.ndarray,
    sensor_size: tuple[int, int],
    bin_us: int = 1_000_000,
    *,
    t0: int | None = None,
    n_bins: int | None = None,
) -> np.ndarray:
    """Whole-sensor event-count frames (n_bins, height, width) int32, both polarities.

    For SAD baselines and pictures: nothing filtered or selected.  ``t0`` defaults to the
    first event, ``n_bins`` to as many bins as reach the last event.
    """
    w, h = sensor_size
    flat = ev["y"].astype(np.int32) * w + ev["x"]
    return _bin_counts(ev["t"], flat, w * h, bin_us, t0, n_bins).reshape(-1, h, w)


@dataclass
class FrontEnd:
    """The Speck DVS front end: hot-pixel mute -> polarity merge -> ROI -> stride select.

    Every stage is a per-pixel decision (the hot-pixel one is made from the whole call's
    counts first, as the chip measures before it mutes), so the chain collapses into one
    lookup table from sensor pixel to input index (-1 = dropped).  That is both exact and
    the fastest thing numpy can do: one multiply-add, one gather, one compress.
    """

    sensor_size: tuple[int, int] = (128, 128)
    roi_origin: tuple[int, int] = (23, 0)
    roi_cut: tuple[int, int] = (102, 79)
    stride: int = 8
    pixel: tuple[int, int] = (3, 3)
    hot_pixel_hz: float | None = None
    bin_us: int = 1_000_000
    _lut: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        w, h = self.sensor_size
        (x0, y0), (x1, y1) = self.roi_origin, self.roi_cut
        if not (0 <= x0 <= x1 < w and 0 <= y0 <= y1 < h):
            raise ValueError(f"ROI {self.roi_origin}..{self.roi_cut} not inside sensor {self.sensor_size}")
        k = self.stride
        if k < 1 or not (0 <= self.pixel[0] < k and 0 <= self.pixel[1] < k):
            raise ValueError(f"pixel {self.pixel} not inside a {k}x{k} block")
        wi, hi = self.input_shape
        if wi == 0 or hi == 0:
            raise ValueError("ROI smaller than one stride block")
        xs = np.arange(w) - x0
        ys = np.arange(h) - y0
        # Blocks cut by the ROI's right/bottom edge are dropped, as input_shape floors.
        okx = (xs >= 0) & (xs < wi * k) & (xs % k == self.pixel[0])
        oky = (ys >= 0) & (ys < hi * k) & (ys % k == self.pixel[1])
        lut = (ys[:, None] // k) * wi + (xs[None, :] // k)
        lut = np.where(oky[:, None] & okx[None, :], lut, -1).astype(np.int32)
        self._lut = lut.ravel()

    @classmethod
    def from_preprocessing(cls, p: Preprocessing) -> FrontEnd:
        return cls(
            sensor_size=tuple(p.sensor_size),
            roi_origin=tuple(p.roi_origin),
            roi_cut=tuple(p.roi_cut),
            stride=p.stride,
            pixel=tuple(p.pixel),
            hot_pixel_hz=p.hot_pixel_hz,
            bin_us=p.bin_us,
        )

    @property
    def roi_size(self) -> tuple[int, int]:
        return (self.roi_cut[0] - self.roi_origin[0] + 1, self.roi_cut[1] - self.roi_origin[1] + 1)

    @property
    def input_shape(self) -> tuple[int, int]:
        """(width, height) of the selected input grid (frames are (height, width))."""
        w, h = self.roi_size
        return (w // self.stride, h // self.stride)

    @property
    def n_inputs(self) -> int:
        w, h = self.input_shape
        return w * h

    def lookup_table(self) -> np.ndarray:
        """(height, width) int32: input index of each sensor pixel, -1 where dropped."""
        return self._lut.reshape(self.sensor_size[1], self.sensor_size[0]).copy()

    def hot_mask(self, ev: np.ndarray, *, duration_us: int | None = None) -> np.ndarray:
        """The (height, width) mask of pixels this call would mute (all False when off)."""
        w, h = self.sensor_size
        if self.hot_pixel_hz is None:
            return np.zeros((h, w), dtype=bool)
        return hot_pixel_mask(ev, self.sensor_size, self.hot_pixel_hz, duration_us=duration_us)

    def __call__(
        self, ev: np.ndarray, *, duration_us: int | None = None, hot_mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sensor events -> (t int64, idx int32) of the events reaching the network input.

        ``hot_mask`` overrides the per-call hot-pixel decision (e.g. from a
        :class:`HotPixelTracker`); otherwise it is computed from ``ev`` itself, as count /
        ``duration_us`` (default: the span of ``ev``, at least 1 s).  Passing a short
        chunk's own length (tens of ms) makes a busy edge look hot - feed live chunks
        through a tracker instead.
        """
        w, h = self.sensor_size
        if ev.size and (int(ev["x"].max()) >= w or int(ev["y"].max()) >= h):
            raise EventError(f"events beyond sensor size {self.sensor_size}")
        lut = self._lut
        if hot_mask is not None:
            lut = np.where(np.asarray(hot_mask).ravel(), -1, lut).astype(np.int32)
        flat = ev["y"].astype(np.intp)
        flat *= w
        flat += ev["x"]
        idx = np.take(lut, flat)
        sel = np.flatnonzero(idx >= 0)
        t, idx = ev["t"][sel], idx[sel]
        if hot_mask is None and self.hot_pixel_hz is not None:
            # Muting only matters for pixels that survive selection, and selection maps
            # those one-to-one onto inputs, so counting per input gives the same decision
            # as counting the whole sensor - at 1/164 of the cost.
            if duration_us is None:
                span = int(ev["t"][-1] - ev["t"][0]) if ev.size else 0
                duration_us = max(span, DEFAULT_HOT_WINDOW_US)
            counts = np.bincount(idx, minlength=self.n_inputs)
            hot = counts > self.hot_pixel_hz * (duration_us / 1e6)
            if hot.any():
                keep = ~hot[idx]
                t, idx = t[keep], idx[keep]
        return t, idx

    def frames(
        self,
        ev: np.ndarray,
        bin_us: int | None = None,
        t0: int | None = None,
        n_bins: int | None = None,
        *,
        duration_us: int | None = None,
    ) -> np.ndarray:
        """Input-grid event-count frames (n_bins, height_in, width_in) int32.

        The hot-pixel decision is taken over all of ``ev``.  ``t0`` defaults to the first
        event (pass 0 for recordings that start at time 0), ``n_bins`` to as many bins as
        reach the last event; events outside are ignored.
        """
        bin_us = self.bin_us if bin_us is None else int(bin_us)
        if t0 is None and ev.size:
            t0 = int(ev["t"][0])
        t, idx = self(ev, duration_us=duration_us)
        wi, hi = self.input_shape
        if n_bins is None:
            n_bins = (int(ev["t"][-1]) - t0) // bin_us + 1 if ev.size and ev["t"][-1] >= t0 else 0
        return _bin_counts(t, idx, wi * hi, bin_us, t0, n_bins).reshape(-1, hi, wi)


class HotPixelTracker:
    """Hot-pixel muting across chunks of a live stream.

    Keeps an exponentially-weighted per-pixel rate with time constant ``tau_us`` and mutes
    a pixel while that rate exceeds ``max_hz``.  Per-call filtering of a 10 ms USB packet
    cannot tell a hot pixel from a busy edge; a running rate can.  The rate is updated
    with a chunk's counts before that chunk is filtered, so a freshly hot pixel is muted
    once its rate estimate (which rises with time constant ``tau_us``) crosses the limit.
    """

    def __init__(self, sensor_size: tuple[int, int], max_hz: float, tau_us: int = 1_000_000) -> None:
        self.sensor_size = tuple(sensor_size)
        self.max_hz = float(max_hz)
        self.tau_us = int(tau_us)
        w, h = self.sensor_size
        self.rate_hz = np.zeros(w * h, dtype=np.float64)
        self.t_last: int | None = None

    def update(self, ev: np.ndarray, *, t_end: int | None = None) -> np.ndarray:
        """Fold in a chunk; return the (height, width) mute mask for it."""
        w, h = self.sensor_size
        if t_end is None:
            t_end = int(ev["t"][-1]) + 1 if ev.size else (self.t_last or 0)
        if self.t_last is None:
            self.t_last = int(ev["t"][0]) if ev.size else t_end
        dt = max(t_end - self.t_last, 0)
        self.rate_hz *= math.exp(-dt / self.tau_us)
        if ev.size:
            counts = np.bincount(ev["y"].astype(np.int32) * w + ev["x"], minlength=w * h)
            self.rate_hz += counts * (1e6 / self.tau_us)
        self.t_last = max(t_end, self.t_last)
        return (self.rate_hz > self.max_hz).reshape(h, w)

    def reset(self) -> None:
        self.rate_hz[:] = 0.0
        self.t_last = None
