"""Event files: a streamed reader for each format (.npy, .npz, .csv, .aedat4) and writers.

Like python-can's log readers and writers: every format becomes the same structured array
(:data:`lensd.core.events.EVENT_DTYPE`), read in bounded chunks, every defect an
:class:`~lensd.core.events.EventError` that names the file and the reason.
"""
from __future__ import annotations

import bisect
import math
import os
import warnings
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lensd.core.events import (
    EVENT_DTYPE,
    EventError,
    EventOrderError,
    empty_events,
    find_field,
    from_columns,
    sort_events,
    validate,
)
from lensd.io.fileio import atomic_write as _atomic_write

PathLike = str | os.PathLike[str]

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
        name = find_field(dtype.names, c)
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
                        name = find_field(infos, c)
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
                    name = find_field(head, c)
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
            yield from_columns(*cols, where, self.sensor_size)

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


