"""Event recordings on disk: an appendable ``.npy`` written chunk by chunk, read in chunks.

The layout is a plain NumPy ``.npy`` file (format 1.0) of :data:`lensd.core.events.EVENT_DTYPE`
records whose header is written with room to spare (:data:`HEADER_BYTES`, a multiple of 64)
so that its ``shape`` can be rewritten in place after every appended chunk. So:

* ``numpy.load(path)`` (or ``mmap_mode="r"``) and ``lensd.io.eventfiles.read_events`` read it as is;
* appending costs one ``write`` of the new records and one 256-byte header rewrite, and the
  writer holds no events: memory stays bounded however long the recording runs;
* a crash leaves a valid file holding every chunk whose header update finished (records
  written after it are past the header's count and ignored; :class:`EventRecorder` in
  append mode cuts them off).

Readers that must not hold a whole recording (training an hour-long route) use
:func:`iter_event_chunks`, which memory-maps ``.npy`` files and yields bounded slices.

Beside a recording ``FILE.npy``, its sidecar ``FILE.npy.json`` (:func:`write_sidecar`) says
what it is and anchors the device clock to the wall clock: ``wall_time_s`` (unix seconds) is
device time ``device_t_us_at_wall_time``, and ``device_rate`` device seconds pass per wall
second (1 on a Speck; the sim's ``speed``). :func:`lensd.teach.route.read_anchor` turns it into a
:class:`lensd.teach.route.ClockAnchor`, which puts positions logged on the wall clock onto the
events' clock.
"""
from __future__ import annotations

import ast
import json
import os
import shutil
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lensd.core.events import EVENT_DTYPE, EventError
from lensd.errors import OutputError
from lensd.io.eventfiles import read_events

HEADER_BYTES = 256
_MAGIC = b"\x93NUMPY\x01\x00"
_DESCR = np.lib.format.dtype_to_descr(EVENT_DTYPE)
_ITEM = EVENT_DTYPE.itemsize


def _header(n: int) -> bytes:
    text = "{'descr': %r, 'fortran_order': False, 'shape': (%d,), }" % (_DESCR, n)
    body_len = HEADER_BYTES - len(_MAGIC) - 2
    body = text.encode("latin1")
    if len(body) + 1 > body_len:  # pragma: no cover - 2^63 records still fit
        raise EventError("recording header overflow")
    body = body + b" " * (body_len - len(body) - 1) + b"\n"
    return _MAGIC + body_len.to_bytes(2, "little") + body


def _read_count(f, where: str) -> int:
    """The record count of an appendable recording (EventError if it is not one)."""
    head = f.read(HEADER_BYTES)
    if len(head) < HEADER_BYTES or head[:8] != _MAGIC:
        raise EventError(f"{where}: not an appendable lensd recording (.npy 1.0 with a {HEADER_BYTES}-byte header)")
    hlen = int.from_bytes(head[8:10], "little")
    if 10 + hlen != HEADER_BYTES:
        raise EventError(f"{where}: header is {10 + hlen} bytes, an appendable recording has {HEADER_BYTES}")
    try:
        d = ast.literal_eval(head[10:].decode("latin1").strip())
    except (ValueError, SyntaxError) as e:
        raise EventError(f"{where}: unreadable .npy header ({e})") from None
    if not isinstance(d, dict) or np.dtype(np.lib.format.descr_to_dtype(d.get("descr"))) != EVENT_DTYPE:
        raise EventError(f"{where}: records are not lensd events (t, x, y, p)")
    shape = d.get("shape")
    if d.get("fortran_order") or not (isinstance(shape, tuple) and len(shape) == 1 and isinstance(shape[0], int)):
        raise EventError(f"{where}: expected a 1-D C-order event array, got shape {shape!r}")
    return shape[0]


class EventRecorder:
    """Append sorted event chunks to an appendable ``.npy`` recording.

    ``append`` refuses events out of time order (within a chunk or against the previous
    chunk): a recording is always sorted, as every reader assumes. With ``append=True`` an
    existing recording is continued (its events stay, later events go after them).
    Usable as a context manager; ``close`` is idempotent.
    """

    def __init__(self, path: str | os.PathLike[str], *, append: bool = False, sensor_size: tuple[int, int] | None = None):
        self.path = Path(path)
        if self.path.suffix.lower() != ".npy":
            raise EventError(f"{self.path}: a recording is an .npy file (appendable layout)")
        self.sensor_size = None if sensor_size is None else tuple(sensor_size)
        self.count = 0
        self.t_first: int | None = None
        self.t_last: int | None = None
        if append and self.path.exists():
            self._f = open(self.path, "r+b")
            self.count = _read_count(self._f, str(self.path))
            if self.count:
                self._f.seek(HEADER_BYTES + (self.count - 1) * _ITEM)
                last = np.frombuffer(self._f.read(_ITEM), dtype=EVENT_DTYPE)
                if len(last) != 1:
                    self._f.close()
                    raise EventError(f"{self.path}: truncated (header counts {self.count} events)")
                self.t_last = int(last["t"][0])
                self._f.seek(HEADER_BYTES)
                self.t_first = int(np.frombuffer(self._f.read(_ITEM), dtype=EVENT_DTYPE)["t"][0])
            self._f.truncate(HEADER_BYTES + self.count * _ITEM)  # drop records past the count
        else:  # lensd does not invent directories (the one rule of every output)
            try:
                self._f = open(self.path, "w+b")
            except OSError as e:
                raise OutputError(f"cannot write the recording {str(self.path)!r}: {e.strerror or e}") from None
            self._f.write(_header(0))
        self._f.seek(HEADER_BYTES + self.count * _ITEM)
        self.closed = False

    def append(self, ev: np.ndarray) -> None:
        """Write one chunk (``EVENT_DTYPE``, sorted, not before the previous chunk)."""
        if self.closed:
            raise EventError(f"{self.path}: recording is closed")
        if not isinstance(ev, np.ndarray) or ev.dtype != EVENT_DTYPE or ev.ndim != 1:
            raise EventError(f"a recorded chunk must be a 1-D EVENT_DTYPE array, got {getattr(ev, 'dtype', type(ev))}")
        if not len(ev):
            return
        t = ev["t"]
        if self.t_last is not None and t[0] < self.t_last:
            raise EventError(f"{self.path}: events out of time order: this chunk starts at {t[0] / 1e6:.3f} s, the "
                             f"recording already reaches {self.t_last / 1e6:.3f} s (appending needs the same device clock)")
        if (t[0] < 0) or (len(t) > 1 and np.any(t[1:] < t[:-1])):
            raise EventError(f"{self.path}: events out of time order within a chunk (recordings are sorted)")
        if self.sensor_size is not None:
            w, h = self.sensor_size
            if int(ev["x"].max()) >= w or int(ev["y"].max()) >= h:
                raise EventError(f"{self.path}: events beyond sensor size {self.sensor_size}")
        self._f.write(np.ascontiguousarray(ev).tobytes())
        self.count += len(ev)
        if self.t_first is None:
            self.t_first = int(t[0])
        self.t_last = int(t[-1])
        end = self._f.tell()
        self._f.seek(0)
        self._f.write(_header(self.count))
        self._f.seek(end)

    __call__ = append  # a recorder is a device event tap

    @property
    def bytes(self) -> int:
        """The file's size as the header counts it (header + records)."""
        return HEADER_BYTES + self.count * _ITEM

    def flush(self) -> None:
        if not self.closed:
            self._f.flush()
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self.closed:
            self.flush()
            self._f.close()
            self.closed = True

    def __enter__(self) -> EventRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- progress and the free-space floor -----------------------------------------------------------


@dataclass(frozen=True)
class RecordingProgress:
    """Where a recording is: events and bytes written, their rates over the last few seconds
    (wall clock), the free space on its disk, the minutes left at this rate before the
    floor, and ``stop`` (the reason) once the free space fell below the floor."""

    events: int
    bytes: int
    events_per_s: float
    bytes_per_s: float
    free_bytes: int
    floor_bytes: int
    minutes_left: float | None
    stop: str | None = None

    def text(self) -> str:
        left = "" if self.minutes_left is None else f", ~{self.minutes_left:.0f} min left"
        return (f"recording: {self.events_per_s / 1e3:.1f} kev/s, {_size(self.bytes)} written "
                f"({_size(self.bytes_per_s)}/s), {_size(self.free_bytes)} free{left}")

    def fields(self) -> dict:
        """For the bus (``lensd.teach/1``) and the sidecar."""
        return {"bytes": int(self.bytes), "bytes_per_s": round(float(self.bytes_per_s), 1),
                "free_bytes": int(self.free_bytes),
                "minutes_left": None if self.minutes_left is None else round(float(self.minutes_left), 1)}


def _size(n: float) -> str:
    for unit, div in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(n) >= div:
            return f"{n / div:.1f} {unit}"
    return f"{n:.0f} B"


class RecordingMonitor:
    """Watches a recording's growth and its disk: :meth:`check` (at most every
    ``every_s``, else None) gives a :class:`RecordingProgress`, with ``stop`` set once the
    disk's free space is below ``floor_bytes`` — the caller then ends the recording (closing
    it leaves a valid file: the header counts every chunk written). ``disk_usage`` and
    ``clock`` are handed in by tests."""

    def __init__(self, recorder: EventRecorder, floor_bytes: int, *, every_s: float = 1.0, window_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic,
                 disk_usage: Callable[[str], object] = shutil.disk_usage) -> None:
        self.rec = recorder
        self.floor = int(floor_bytes)
        self.every = float(every_s)
        self.window = float(window_s)
        self._clock = clock
        self._du = disk_usage
        self._hist: deque[tuple[float, int, int]] = deque()
        self._last: float | None = None
        self.last: RecordingProgress | None = None

    def check(self, force: bool = False) -> RecordingProgress | None:
        now = self._clock()
        if not force and self._last is not None and now - self._last < self.every:
            return None
        self._last = now
        n, b = self.rec.count, self.rec.bytes
        self._hist.append((now, n, b))
        while len(self._hist) > 2 and now - self._hist[0][0] > self.window:
            self._hist.popleft()
        t0, n0, b0 = self._hist[0]
        dt = now - t0
        eps = (n - n0) / dt if dt > 0 else 0.0
        bps = (b - b0) / dt if dt > 0 else 0.0
        try:
            free = int(self._du(str(self.rec.path.parent)).free)
        except OSError:
            free = -1
        left = (free - self.floor) / bps / 60.0 if bps > 0 and free >= 0 else None
        stop = None
        if 0 <= free < self.floor:
            stop = (f"free space on {self.rec.path.parent} is {_size(free)}, below the floor of {_size(self.floor)} "
                    "(recording.min_free_mb): recording ended")
            left = 0.0
        self.last = RecordingProgress(n, b, eps, bps, free, self.floor, None if left is None else max(left, 0.0), stop)
        return self.last


def open_events(path: str | os.PathLike[str]) -> np.ndarray:
    """An event file as an EVENT_DTYPE array without reading it all: ``.npy`` files of
    lensd events are memory-mapped (read-only), anything else is read with
    :func:`lensd.io.eventfiles.read_events`."""
    p = Path(path)
    if p.suffix.lower() == ".npy" and p.is_file():
        try:
            a = np.load(p, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise EventError(f"{p}: not a readable .npy event file ({e})") from None
        if a.dtype == EVENT_DTYPE and a.ndim == 1:
            return a
    return read_events(p)


def iter_event_chunks(path: str | os.PathLike[str], chunk_events: int = 1 << 20) -> Iterator[np.ndarray]:
    """Yield a recording's events in time order, at most ``chunk_events`` at a time (copies,
    so a memory-mapped file is never held whole). Raises EventError on unsorted data."""
    if chunk_events < 1:
        raise ValueError("chunk_events must be >= 1")
    a = open_events(path)
    last = None
    for i in range(0, len(a), chunk_events):
        c = np.array(a[i : i + chunk_events])
        t = c["t"]
        if (last is not None and t[0] < last) or np.any(t[1:] < t[:-1]):
            raise EventError(f"{path}: events are not sorted by time")
        if t[0] < 0:
            raise EventError(f"{path}: negative time")
        last = int(t[-1])
        yield c


# --- the sidecar --------------------------------------------------------------------------------

SIDECAR_FORMAT = "lensd appendable .npy events (t µs device time, x, y, p)"
ANCHOR_FIELDS = ("wall_time_s", "device_t_us_at_wall_time")


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """``FILE.npy`` -> ``FILE.npy.json``."""
    return Path(str(path) + ".json")


def write_sidecar(path: str | os.PathLike[str], *, events: int, wall_time_s: float | None,
                  device_t_us: int | None, rate: float = 1.0, **extra) -> Path:
    """Write ``FILE.npy.json``: the format, the event count and the clock anchor (left out
    when no bin was seen: then there is no instant known on both clocks)."""
    meta: dict = {"format": SIDECAR_FORMAT, "events": int(events)}
    if wall_time_s is not None and device_t_us is not None:
        meta.update({"wall_time_s": float(wall_time_s), "device_t_us_at_wall_time": int(device_t_us),
                     "device_rate": float(rate)})
    meta.update(extra)
    p = sidecar_path(path)
    p.write_text(json.dumps(meta, indent=2) + "\n")
    return p
