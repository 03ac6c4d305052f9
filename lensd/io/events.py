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
* Sizes are ``(width, height)``, i.e. ``(x, y)``, like :class:`lensd.io.mapfile.Preprocessing`.
  Frames are ``(n_bins, height, width)`` arrays, so ``frame[b, y, x]``.
* Input neuron indices are row-major over the selected grid: ``idx = y_sel * W_in + x_sel``,
  which is also ``frames(...).reshape(n_bins, -1)``'s column order.
"""
from __future__ import annotations

from lensd.errors import DataError

import bisect
import math
import os
import warnings
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover - import only for type hints
    from lensd.io.mapfile import Preprocessing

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
    return sort_events(_columns(t, x, y, p, where, sensor_size))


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


#
# Every reader streams: a file is opened (its header checked, nothing allocated), then read
# in chunks of ``CHUNK_EVENTS`` records, each checked like a whole file would be. So a
# recording of any length is replayed in bounded memory, and every defect (a bad header,
# a header claiming more data than the file holds, a bad value in the millionth record) is
# an EventError naming the file and the reason, raised before anything that size is
# allocated. ``read_events`` is the same chunks gathered into one array.

CHUNK_EVENTS = 1 << 16
"""Records per chunk (~0.85 MB of EVENT_DTYPE): what a streamed reader holds at a time."""
MAX_NPY_HEADER = 1 << 16
"""numpy writes headers of ~100 bytes (its own reader stops at 10 000); longer is refused."""
MAX_CSV_LINE = 4096
MAX_DISORDER_CHUNKS = 4
"""A streamed file may be out of time order by at most this many chunks (merged USB packets
are a few microseconds out of order); :func:`read_events` sorts any file in memory."""
_DEFLATE_MAX_RATIO = 1032  # the most deflate can expand: a member declaring more is lying
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate"}


def _find_field(names, canonical: str) -> str | None:
    lowered = {n.lower(): n for n in names}
    for alias in _ALIASES[canonical]:
        if alias in lowered:
            return lowered[alias]
    return None


def _columns(t, x, y, p, where: str, sensor_size) -> np.ndarray:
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


def _event_fields(dtype: np.dtype, shape: tuple[int, ...], where: str) -> list[str]:
    """The field names holding t, x, y, p, or EventError saying what is wrong."""
    if dtype.names is None:
        raise EventError(
            f"{where}: expected a structured array with fields t, x, y, p; got a plain {dtype} array of shape {shape}"
        )
    if len(shape) != 1:
        raise EventError(f"{where}: expected a 1-D event array, got shape {shape}")
    out = []
    for c in "txyp":
        name = _find_field(dtype.names, c)
        if name is None:
            have = ", ".join(dtype.names)
            raise EventError(f"{where}: missing field '{c}' (have {_cap(have)})")
        ft = dtype.fields[name][0]
        if ft.shape or ft.kind not in "biuf":
            raise EventError(f"{where}: field {name!r} must be a numeric scalar, got {_cap(str(ft))}")
        out.append(name)
    return out


def _cap(text: str, limit: int = 200) -> str:
    """A piece of a file echoed in a message, never longer than ``limit``."""
    text = text.replace("\n", " ").replace("\r", " ")
    return text if len(text) <= limit else text[: limit - 1] + "…"


@dataclass(frozen=True)
class _NpyHeader:
    dtype: np.dtype
    shape: tuple[int, ...]
    offset: int  # where the data starts
    n: int  # elements

    @property
    def nbytes(self) -> int:
        return self.n * self.dtype.itemsize


def _read_exact(f, n: int, where: str, what: str) -> bytes:
    b = f.read(n)
    if len(b) != n:
        raise EventError(f"{where}: truncated {what} ({len(b)} of {n} bytes)")
    return b


def _npy_header(f, where: str) -> _NpyHeader:
    """Parse a .npy header from ``f`` with bounded reads, refusing anything odd."""
    import ast

    magic = _read_exact(f, 8, where, ".npy header")
    if magic[:6] != _NPY_MAGIC:
        raise EventError(f"{where}: not a .npy file (bad magic {magic[:6]!r})")
    major = magic[6]
    if major not in (1, 2, 3):
        raise EventError(f"{where}: unsupported .npy format version {major}.{magic[7]}")
    width = 2 if major == 1 else 4
    hlen = int.from_bytes(_read_exact(f, width, where, ".npy header"), "little")
    if hlen > MAX_NPY_HEADER:
        raise EventError(f"{where}: .npy header of {hlen} bytes (at most {MAX_NPY_HEADER} accepted)")
    raw = _read_exact(f, hlen, where, ".npy header")
    try:
        text = raw.decode("latin1" if major < 3 else "utf-8")
        with warnings.catch_warnings():  # a mangled header must not print SyntaxWarnings
            warnings.simplefilter("ignore")
            d = ast.literal_eval(text)
    except Exception as e:  # SyntaxError, ValueError, RecursionError, MemoryError, ...: all a bad header
        raise EventError(f"{where}: malformed .npy header ({type(e).__name__})") from None
    if not isinstance(d, dict) or set(d) != {"descr", "fortran_order", "shape"}:
        raise EventError(f"{where}: malformed .npy header (need descr, fortran_order, shape): {_cap(text.strip())}")
    shape = d["shape"]
    if not (isinstance(shape, tuple) and len(shape) <= 32
            and all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**62 for s in shape)):
        raise EventError(f"{where}: malformed .npy shape {_cap(repr(shape))}")
    if not isinstance(d["fortran_order"], bool):
        raise EventError(f"{where}: malformed .npy header (fortran_order is not a boolean)")
    try:
        dtype = np.lib.format.descr_to_dtype(d["descr"])
    except Exception as e:
        raise EventError(f"{where}: .npy header has an unusable dtype {_cap(repr(d['descr']))} ({type(e).__name__})") from None
    if dtype.hasobject:
        raise EventError(f"{where}: not a plain .npy array (it holds Python objects, which would need pickle)")
    return _NpyHeader(dtype, shape, 8 + width + hlen, math.prod(shape))


def _check_size(where: str, h: _NpyHeader, available: int, what: str = "file") -> None:
    if h.nbytes > available:
        raise EventError(
            f"{where}: truncated: the header says {h.n} records of {h.dtype.itemsize} bytes "
            f"({h.nbytes} bytes), the {what} holds {available}"
        )


class _NpyReader:
    def __init__(self, path: Path, where: str) -> None:
        self.path, self.where = path, where
        size = path.stat().st_size
        with open(path, "rb") as f:
            self.h = _npy_header(f, where)
        self.fields = _event_fields(self.h.dtype, self.h.shape, where)
        _check_size(where, self.h, size - self.h.offset)
        self.n: int | None = self.h.n

    def raw(self, chunk: int) -> Iterator[tuple[int, list[np.ndarray]]]:
        dt, item = self.h.dtype, self.h.dtype.itemsize
        with open(self.path, "rb") as f:
            f.seek(self.h.offset)
            done = 0
            while done < self.h.n:
                k = min(chunk, self.h.n - done)
                buf = f.read(k * item)
                if len(buf) != k * item:
                    raise EventError(f"{self.where}: truncated at record {done + len(buf) // item} (the file shrank?)")
                a = np.frombuffer(buf, dtype=dt)
                yield done, [a[n] for n in self.fields]
                done += k


class _NpzReader:
    """One ``events`` member (structured) or four plain members t, x, y, p (aliases too)."""

    def __init__(self, path: Path, where: str) -> None:
        self.path, self.where = path, where
        self.file_size = path.stat().st_size
        try:
            with zipfile.ZipFile(path) as zf:
                infos = {i.filename[:-4] if i.filename.endswith(".npy") else i.filename: i for i in zf.infolist()}
                if "events" in infos:
                    self.members = [("events", infos["events"])]
                else:
                    self.members = []
                    for c in "txyp":
                        name = _find_field(infos, c)
                        if name is None:
                            keys = ", ".join(sorted(infos)) or "none"
                            raise EventError(f"{where}: no 'events' array and no '{c}' array (keys: {_cap(keys)})")
                        self.members.append((name, infos[name]))
                self.headers = [self._member_header(zf, k, i) for k, i in self.members]
        except EventError:
            raise
        except Exception as e:  # zipfile/zlib raise a zoo of types on corrupt input
            raise EventError(f"{where}: truncated or corrupt .npz file ({type(e).__name__}: {_cap(str(e))})") from None
        if len(self.members) == 1:
            self.fields = _event_fields(self.headers[0].dtype, self.headers[0].shape, f"{where}[events]")
        else:
            for (k, _), h in zip(self.members, self.headers):
                if h.dtype.names is not None or len(h.shape) != 1 or h.dtype.kind not in "biuf":
                    raise EventError(f"{where}[{k}]: must be a 1-D numeric array, got {_cap(str(h.dtype))} {h.shape}")
            if len({h.n for h in self.headers}) != 1:
                raise EventError(f"{where}: fields have different lengths {[h.n for h in self.headers]}")
        self.n: int | None = self.headers[0].n

    def _member_header(self, zf: zipfile.ZipFile, key: str, info: zipfile.ZipInfo) -> _NpyHeader:
        w = f"{self.where}[{key}]"
        if info.compress_type not in _ZIP_METHODS:
            raise EventError(f"{w}: zip compression method {info.compress_type} refused (numpy writes stored or deflate)")
        if info.file_size > self.file_size * (1 if info.compress_type == zipfile.ZIP_STORED else _DEFLATE_MAX_RATIO) + 4096:
            raise EventError(f"{w}: declares {info.file_size} bytes, more than a {self.file_size}-byte file can hold")
        with zf.open(info) as f:
            h = _npy_header(f, w)
        _check_size(w, h, info.file_size - h.offset, "zip member")
        return h

    def raw(self, chunk: int) -> Iterator[tuple[int, list[np.ndarray]]]:
        try:
            with zipfile.ZipFile(self.path) as zf:
                streams = []
                for (_, info), h in zip(self.members, self.headers):
                    f = zf.open(info)
                    streams.append(f)
                    _read_exact(f, h.offset, self.where, "zip member")  # skip the (checked) header
                done, n = 0, self.n or 0
                while done < n:
                    k = min(chunk, n - done)
                    cols = []
                    for f, h in zip(streams, self.headers):
                        buf = _read_exact(f, k * h.dtype.itemsize, self.where, f"data at record {done}")
                        cols.append(np.frombuffer(buf, dtype=h.dtype))
                    if len(cols) == 1:
                        cols = [cols[0][name] for name in self.fields]
                    yield done, cols
                    done += k
                for f in streams:
                    while f.read(1 << 20):  # to the end (zipfile checks the CRC there), in bounded reads
                        pass
                    f.close()
        except EventError:
            raise
        except Exception as e:
            raise EventError(f"{self.where}: truncated or corrupt .npz file ({type(e).__name__}: {_cap(str(e))})") from None


class _CsvReader:
    """``t,x,y,p`` integer lines; an optional header names the columns in any order."""

    def __init__(self, path: Path, where: str) -> None:
        self.path, self.where = path, where
        self.n: int | None = None
        self.order = [0, 1, 2, 3]
        self.body_line = None  # 0-based line where data starts (None: no data)
        for i, ln in self._lines():
            s = ln.strip()
            if not s or s.startswith("#"):
                continue
            if any(ch.isalpha() for ch in ln):
                head = [h.strip().lower() for h in ln.split(",")]
                self.order = []
                for c in "txyp":
                    name = _find_field(head, c)
                    if name is None:
                        raise EventError(f"{where}: line {i + 1}: header has no '{c}' column ({_cap(s)})")
                    self.order.append(head.index(name))
                self.body_line = i + 1
            else:
                self.body_line = i
            break
        self.n_cols = max(self.order) + 1

    def _lines(self) -> Iterator[tuple[int, str]]:
        try:
            with open(self.path, encoding="utf-8", newline="") as f:
                i = 0
                while True:
                    ln = f.readline(MAX_CSV_LINE + 1)
                    if not ln:
                        return
                    if len(ln) > MAX_CSV_LINE:
                        raise EventError(f"{self.where}: line {i + 1} is longer than {MAX_CSV_LINE} characters")
                    yield i, ln
                    i += 1
        except UnicodeDecodeError as e:
            raise EventError(f"{self.where}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None
        except OSError as e:
            raise EventError(f"{self.where}: cannot read ({e.strerror or e})") from None

    def raw(self, chunk: int) -> Iterator[tuple[int, list[np.ndarray]]]:
        if self.body_line is None:
            return
        batch: list[str] = []
        first = self.body_line
        done = 0
        width: list[int] = []
        for i, ln in self._lines():
            if i < self.body_line:
                continue
            if not batch:
                first = i
            batch.append(ln)
            if len(batch) >= chunk:
                cols = self._parse(batch, first, width)
                if cols is not None:
                    yield done, cols
                    done += len(cols[0])
                batch = []
        if batch:
            cols = self._parse(batch, first, width)
            if cols is not None:
                yield done, cols

    def _parse(self, batch: list[str], first: int, width: list[int]) -> list[np.ndarray] | None:
        body = [ln.split("#", 1)[0] for ln in batch]
        if not any(b.strip() for b in body):
            return None
        try:
            with np.errstate(all="raise"):
                data = np.loadtxt(body, delimiter=",", dtype=np.int64, ndmin=2)
        except Exception:  # ValueError, OverflowError, ...: find the line and say why
            self._bad_line(batch, first, width)
            raise EventError(f"{self.where}: malformed CSV near line {first + 1}") from None
        if data.size == 0:
            return None
        if width and data.shape[1] != width[0]:
            self._bad_line(batch, first, width)
        width[:] = [data.shape[1]]
        if data.shape[1] < self.n_cols:
            raise EventError(f"{self.where}: expected at least {self.n_cols} columns, got {data.shape[1]}")
        return [data[:, j] for j in self.order]

    def _bad_line(self, batch: list[str], first: int, width: list[int]) -> None:
        w = width[0] if width else None
        for k, raw in enumerate(batch):
            ln = raw.split("#", 1)[0].strip()
            if not ln:
                continue
            fields = [f.strip() for f in ln.split(",")]
            if w is None:
                w = len(fields)
            if len(fields) != w or len(fields) < self.n_cols:
                raise EventError(
                    f"{self.where}: line {first + k + 1}: expected {w} integer columns, got {len(fields)} ({_cap(ln, 80)!r})"
                )
            for f in fields:
                try:
                    v = int(f)
                except ValueError:
                    raise EventError(f"{self.where}: line {first + k + 1}: not an integer: {_cap(f, 80)!r}") from None
                if not -(2**63) <= v < 2**63:
                    raise EventError(f"{self.where}: line {first + k + 1}: integer out of range: {_cap(f, 80)}")


class _AedatReader:
    """AEDAT4 through the optional ``aedat`` package (its decoder yields packets: streamed)."""

    def __init__(self, path: Path, where: str) -> None:
        try:
            import aedat  # type: ignore[import-not-found]
        except ImportError:
            raise EventError("reading AEDAT4 needs the 'aedat' package: pip install lensd[aedat]") from None
        self.path, self.where, self.n = path, where, None
        self._aedat = aedat
        self.sensor_size = None
        try:
            streams = aedat.Decoder(path).id_to_stream()
            ids = [k for k, s in streams.items() if s.get("type") == "events"]
            if not ids:
                raise EventError(f"{where}: no event stream in file")
            self.sid = ids[0]
            if "width" in streams[self.sid]:
                self.sensor_size = (int(streams[self.sid]["width"]), int(streams[self.sid]["height"]))
        except EventError:
            raise
        except Exception as e:  # the Rust decoder raises its own error types
            raise EventError(f"{where}: cannot decode AEDAT4 ({type(e).__name__}: {_cap(str(e))})") from None

    def raw(self, chunk: int) -> Iterator[tuple[int, list[np.ndarray]]]:
        done = 0
        try:
            for pk in self._aedat.Decoder(self.path):
                if pk.get("stream_id") != self.sid or "events" not in pk:
                    continue
                a = pk["events"]
                names = _event_fields(a.dtype, a.shape, self.where)
                yield done, [a[n] for n in names]
                done += len(a)
        except EventError:
            raise
        except Exception as e:
            raise EventError(f"{self.where}: cannot decode AEDAT4 ({type(e).__name__}: {_cap(str(e))})") from None


_READERS = {".npy": _NpyReader, ".npz": _NpzReader, ".csv": _CsvReader, ".aedat4": _AedatReader}


@dataclass(frozen=True)
class EventFileInfo:
    """What one pass over a file found: count, time span and the extent of its events."""

    n_events: int
    t_first: int  # µs; 0 when empty
    t_last: int
    extent: tuple[int, int]  # (max x + 1, max y + 1); (0, 0) when empty


class EventFile:
    """An event file opened for streaming: header checked at open, records read in chunks.

    ``chunks()`` yields validated, time-sorted EVENT_DTYPE arrays of at most about
    ``chunk_events`` records; ``scan()`` is one pass over them. Neither holds more than a
    few chunks, whatever the file's length.
    """

    def __init__(self, path: PathLike, *, sensor_size: tuple[int, int] | None = None,
                 chunk_events: int = CHUNK_EVENTS) -> None:
        import stat

        p = Path(path)
        self.path, self.where = p, str(p)
        cls = _READERS.get(p.suffix.lower())
        if cls is None:
            raise EventError(f"{p}: unknown event file type '{_cap(p.suffix, 40)}' (know {', '.join(_READERS)})")
        try:
            st = p.stat()
        except OSError:
            raise EventError(f"{p}: no such file") from None
        if not stat.S_ISREG(st.st_mode):
            raise EventError(f"{p}: not a regular file")
        self.chunk_events = max(1, int(chunk_events))
        self._cls = cls
        self._reader = self._open()
        self._used = False
        self.sensor_size = sensor_size or getattr(self._reader, "sensor_size", None)

    def _open(self):
        try:
            return self._cls(self.path, self.where)
        except EventError:
            raise
        except OSError as e:
            raise EventError(f"{self.path}: cannot read ({e.strerror or e})") from None

    @property
    def n_events(self) -> int | None:
        """Records in the file when the header says so (.npy, .npz), else None."""
        return self._reader.n

    def raw_chunks(self) -> Iterator[np.ndarray]:
        """Validated chunks in file order (not sorted). Each pass after the first reads the
        header again: a file replaced between passes is read as what it now is."""
        if self._used:
            self._reader = self._open()
        self._used = True
        for start, cols in self._reader.raw(self.chunk_events):
            where = self.where if start == 0 else f"{self.where} (records from {start})"
            yield _columns(*cols, where, self.sensor_size)

    def chunks(self) -> Iterator[np.ndarray]:
        """Time-sorted chunks; a stable sort of the whole file, provided no event is out of
        order by more than :data:`MAX_DISORDER_CHUNKS` chunks (else EventError)."""
        pending: np.ndarray | None = None
        last_t = -1
        seen = 0
        limit = MAX_DISORDER_CHUNKS * self.chunk_events
        for c in self.raw_chunks():
            seen += len(c)
            if not len(c):
                continue
            c = sort_events(c)
            m = int(c["t"][0])
            if m < last_t:
                raise EventOrderError(
                    f"{self.where}: events out of time order by more than {limit} records (near record {seen}): "
                    "sort the file by time to stream it"
                )
            if pending is None:
                pending = c
                continue
            cut = bisect.bisect_right(pending["t"], m)
            if cut:
                out = pending[:cut]
                last_t = int(out["t"][-1])
                yield out
            carry = pending[cut:]
            pending = sort_events(np.concatenate([carry, c])) if len(carry) else c
            if len(carry) > limit:
                raise EventOrderError(
                    f"{self.where}: events out of time order by more than {limit} records (near record {seen}): "
                    "sort the file by time to stream it"
                )
        if pending is not None and len(pending):
            yield pending

    def scan(self) -> EventFileInfo:
        """One pass over the whole file in bounded memory: checks every record."""
        n, t0, t1, mx, my = 0, None, 0, -1, -1
        for c in self.chunks():
            if t0 is None:
                t0 = int(c["t"][0])
            n += len(c)
            t1 = int(c["t"][-1])
            mx, my = max(mx, int(c["x"].max())), max(my, int(c["y"].max()))
        return EventFileInfo(n, t0 or 0, t1, (mx + 1, my + 1))

    def read_all(self) -> np.ndarray:
        """The whole file as one sorted array (any order in the file is fine here)."""
        if self._used:  # the count and the records must come from one reading of the header
            self._reader, self._used = self._open(), False
        n = self.n_events
        try:
            if n is not None:
                ev = np.empty(n, dtype=EVENT_DTYPE)  # n is checked against the file's real size
                at = 0
                for c in self.raw_chunks():
                    ev[at : at + len(c)] = c
                    at += len(c)
                ev = ev[:at]
            else:
                parts = list(self.raw_chunks())
                ev = np.concatenate(parts) if parts else empty_events()
            return sort_events(ev)
        except MemoryError:
            raise EventError(
                f"{self.where}: {n if n is not None else 'the'} events do not fit in memory; "
                "replay it with 'lensd run --source events' (streamed) instead"
            ) from None


def open_events(path: PathLike, *, sensor_size: tuple[int, int] | None = None,
                chunk_events: int = CHUNK_EVENTS) -> EventFile:
    """Open an event file (.npy, .npz, .csv, .aedat4) for streaming; EventError if unusable."""
    return EventFile(path, sensor_size=sensor_size, chunk_events=chunk_events)


def read_events(path: PathLike, *, sensor_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an event file (.npy, .npz, .csv, .aedat4) into a sorted EVENT_DTYPE array.

    Out-of-order events are sorted (stably) rather than rejected: merged USB packets are
    routinely a few microseconds out of order, and nothing downstream cares who sorted.
    Anything else wrong (missing field, negative time, coordinates beyond ``sensor_size``,
    a truncated file, a bad CSV line) raises :class:`EventError` naming the file.
    """
    return open_events(path, sensor_size=sensor_size).read_all()


from lensd.io.fileio import atomic_write as _atomic_write  # noqa: E402  (one writer for all files)


def write_events_npz(path: PathLike, ev: np.ndarray) -> None:
    """Write events as a compressed .npz with one key, ``events`` (atomic)."""
    validate(ev)
    _atomic_write(Path(path), lambda f: np.savez_compressed(f, events=ev))


def write_events_npy(path: PathLike, ev: np.ndarray | Iterator[np.ndarray], n: int | None = None) -> None:
    """Write events as a plain .npy of EVENT_DTYPE (atomic): the format that streams
    with no decompression. ``ev`` may be an array or, with ``n`` given, sorted chunks."""
    if isinstance(ev, np.ndarray):
        validate(ev)
        chunks: Iterator[np.ndarray] = iter([ev])
        n = len(ev)
    elif n is None:
        raise ValueError("writing chunks needs their total count n")
    else:
        chunks = ev

    def write(f) -> None:
        np.lib.format.write_array_header_1_0(
            f, {"descr": np.lib.format.dtype_to_descr(EVENT_DTYPE), "fortran_order": False, "shape": (int(n),)})
        written = 0
        for c in chunks:
            if c.dtype != EVENT_DTYPE:
                raise EventError(f"write_events_npy: chunk is not EVENT_DTYPE ({c.dtype})")
            f.write(np.ascontiguousarray(c).tobytes())
            written += len(c)
        if written != n:
            raise EventError(f"write_events_npy: {written} events written, {n} announced")

    _atomic_write(Path(path), write)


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
