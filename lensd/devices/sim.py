"""The ``sim`` backend: the software Speck2f fed from a synthetic route, an event file or
frames, paced in device time against the wall clock (``speed`` times real time)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from lensd.core.chip import SPIKE_DTYPE, SoftSpeck, check_chip_fit
from lensd.core.events import EVENT_DTYPE, EventError
from lensd.core.frontend import FrontEnd, HotPixelTracker
from lensd.devices.base import SPECK2F_POWER_TRACKS, Device, DeviceError, DeviceLostError, DeviceMapError, PowerReading

if TYPE_CHECKING:
    from lensd.config import Config
    from lensd.io.mapfile import PlaceMap


# --- event sources for the software Speck -------------------------------------------------
#
# A source hands the device the events of a stretch of device time, ``window(t0, t1)``.
# Sources from files stream: they hold a chunk or two of the file, never the recording, so
# the daemon's memory does not grow with the recording's length (a replayed hour costs what
# a replayed minute does). Only sources built from arrays a caller already holds keep them.

IN_MEMORY_MAX_EVENTS = 1 << 22
"""An event file out of time order by more than a few chunks cannot be streamed; up to this
many events (~55 MB) it is sorted in memory instead, beyond it refused with the reason."""


class EventSource:
    """Input events for the software Speck: sensor events (``kind = "sensor"``, through the
    front end) or input-index events already at the network input (``kind = "input"``).

    ``duration_us`` is one pass, in whole seconds so that laps keep bins aligned; with
    ``loop`` the source repeats, shifted in time. ``extent`` is (max x + 1, max y + 1) of a
    sensor source's events (a map whose sensor is smaller cannot run on it).
    """

    kind = "sensor"
    duration_us: int = 1
    loop: bool = True
    description: str = ""
    n_inputs: int | None = None
    extent: tuple[int, int] | None = None

    def sensor_extent(self) -> tuple[int, int] | None:
        """(width, height) the sensor events need at least; None for input-index sources."""
        return self.extent if self.kind == "sensor" else None

    def _segment(self, off0: int, off1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Events with offsets in [off0, off1) of one pass, times as offsets: (t, x or
        input index, y or None, polarity or None)."""
        raise NotImplementedError

    def window(self, t0: int, t1: int):
        """Events in [t0, t1) of the (looped) stream, with times in stream time."""
        t, a, b, _ = self._window(t0, t1, with_p=False)
        return t, a, b

    def window_events(self, t0: int, t1: int) -> np.ndarray:
        """The sensor events in [t0, t1) of the (looped) stream as ``EVENT_DTYPE``, with their
        polarity (0 where the source has none): what a recording of the sensor holds."""
        if self.kind != "sensor":
            raise DeviceError("a frame source has no sensor events")
        t, x, y, p = self._window(t0, t1, with_p=True)
        ev = np.empty(len(t), dtype=EVENT_DTYPE)
        ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, p
        return ev

    def _window(self, t0: int, t1: int, *, with_p: bool):
        out_t, out_a, out_b, out_p = [], [], [], []
        d = max(self.duration_us, 1)
        start = t0
        while start < t1:
            lap, off0 = divmod(start, d)
            if lap > 0 and not self.loop:
                break
            off1 = min(d, off0 + (t1 - start))
            t, a, b, p = self._segment(off0, off1)
            out_t.append(t + lap * d)
            out_a.append(a)
            out_b.append(b)
            if with_p:
                out_p.append(p if p is not None else np.zeros(len(t), np.uint8))
            start += off1 - off0
        t = np.concatenate(out_t) if out_t else np.zeros(0, np.int64)
        if self.kind == "input":
            return t, (np.concatenate(out_a) if out_a else np.zeros(0, np.int64)), None, None
        pol = (np.concatenate(out_p) if out_p else np.zeros(0, np.uint8)) if with_p else None
        return (t, np.concatenate(out_a) if out_a else np.zeros(0, np.uint16),
                np.concatenate(out_b) if out_b else np.zeros(0, np.uint16), pol)


def _whole_seconds(last_offset_us: int) -> int:
    return int(-(-(int(last_offset_us) + 1) // 1_000_000) * 1_000_000)


class ArraySource(EventSource):
    """A source over arrays the caller holds (tests, a recording already in memory)."""

    def __init__(self, t: np.ndarray, x: np.ndarray | None = None, y: np.ndarray | None = None,
                 idx: np.ndarray | None = None, duration_us: int = 0, loop: bool = True,
                 description: str = "", n_inputs: int | None = None, p: np.ndarray | None = None) -> None:
        self.t = np.asarray(t, np.int64)
        self.x, self.y, self.idx, self.p = x, y, idx, p
        self.kind = "input" if idx is not None else "sensor"
        self.duration_us, self.loop, self.description, self.n_inputs = int(duration_us), loop, description, n_inputs
        if self.kind == "sensor":
            self.extent = (int(x.max()) + 1, int(y.max()) + 1) if len(self.t) else (0, 0)

    def _segment(self, off0, off1):
        a, b = np.searchsorted(self.t, [off0, off1])
        if self.idx is not None:
            return self.t[a:b], self.idx[a:b], None, None
        return self.t[a:b], self.x[a:b], self.y[a:b], (self.p[a:b] if self.p is not None else None)


def source_from_events(ev: np.ndarray, loop: bool = True, description: str = "") -> ArraySource:
    """A source over an event array already in memory."""
    # start device time at the recording's first whole second, so its bins stay its bins
    t0 = (int(ev["t"][0]) // 1_000_000) * 1_000_000 if len(ev) else 0
    t = ev["t"].astype(np.int64) - t0
    dur = _whole_seconds(t[-1]) if len(t) else 1_000_000
    return ArraySource(t=t, x=ev["x"], y=ev["y"], p=ev["p"], duration_us=dur, loop=loop, description=description)


class StreamSource(EventSource):
    """Sensor events streamed from an event file: one pass over the file at open checks
    every record and finds its span and extent; windows are then read forward through a
    one-chunk buffer (a new lap, or a step back in time, reopens the file)."""

    def __init__(self, file, *, loop: bool = True, description: str = "") -> None:
        self.file = file
        info = file.scan()
        self.n_events = info.n_events
        self.t0 = (info.t_first // 1_000_000) * 1_000_000
        self.duration_us = _whole_seconds(info.t_last - self.t0) if info.n_events else 1_000_000
        self.extent = info.extent
        self.loop, self.description = loop, description
        self._rewind()

    def _rewind(self) -> None:
        self._chunks = self.file.chunks()
        self._bt = np.zeros(0, np.int64)
        self._bx = self._by = np.zeros(0, np.uint16)
        self._bp = np.zeros(0, np.uint8)
        self._pos = 0  # every event before this offset has been handed out
        self._done = False

    def _segment(self, off0, off1):
        if off0 < self._pos:
            self._rewind()
        ts, xs, ys, ps = [], [], [], []
        while True:
            if not len(self._bt):
                if self._done:
                    break
                c = next(self._chunks, None)
                if c is None:
                    self._done = True
                    break
                self._bt, self._bx, self._by, self._bp = c["t"] - self.t0, c["x"], c["y"], c["p"]
            a, b = np.searchsorted(self._bt, [off0, off1])
            if b > a:
                ts.append(self._bt[a:b])
                xs.append(self._bx[a:b])
                ys.append(self._by[a:b])
                ps.append(self._bp[a:b])
            if b < len(self._bt):
                self._bt, self._bx, self._by, self._bp = self._bt[b:], self._bx[b:], self._by[b:], self._bp[b:]
                break
            self._bt = self._bt[:0]
        self._pos = off1
        if not ts:
            return np.zeros(0, np.int64), np.zeros(0, np.uint16), np.zeros(0, np.uint16), np.zeros(0, np.uint8)
        if len(ts) == 1:
            return ts[0], xs[0], ys[0], ps[0]
        return np.concatenate(ts), np.concatenate(xs), np.concatenate(ys), np.concatenate(ps)


def source_from_file(path: str | Path, *, loop: bool = True, description: str = "",
                     chunk_events: int | None = None) -> EventSource:
    """A streamed source over an event file (EventError, naming the file, if it is unusable).

    A file out of time order by more than a few chunks cannot be streamed: a small one is
    sorted in memory instead, a large one refused with the reason.
    """
    from lensd.core.events import EventOrderError
    from lensd.io.eventfiles import CHUNK_EVENTS, open_events

    f = open_events(path, chunk_events=chunk_events or CHUNK_EVENTS)
    try:
        return StreamSource(f, loop=loop, description=description)
    except EventOrderError:
        if f.n_events is not None and f.n_events > IN_MEMORY_MAX_EVENTS:
            raise
        ev = f.read_all()
        if len(ev) > IN_MEMORY_MAX_EVENTS:
            raise
        return source_from_events(ev, loop=loop, description=description + " (sorted in memory)")


def _rate_code_bin(f: np.ndarray, steps: int, bin_us: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One bin of the rate code: (t offsets within the bin, input index), time-sorted."""
    hit = rng.random((steps, f.shape[0])) < f
    s, p = np.nonzero(hit)
    return s.astype(np.int64) * (bin_us // steps), p


def rate_coded_events(frames01: np.ndarray, steps: int = 1000, bin_us: int = 1_000_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Frames (N, I) of intensities in [0, 1] -> input events by the paper's rate code.

    In each of ``steps`` steps per bin (1 ms for 1000 steps in 1 s) every pixel spikes with
    probability equal to its intensity. Returns (t µs, input index), time-sorted.
    """
    f = np.clip(np.asarray(frames01, dtype=np.float64), 0, 1)
    rng = np.random.default_rng(seed)
    ts, idx = [], []
    for b in range(f.shape[0]):  # one bin at a time keeps memory at steps x inputs
        t, p = _rate_code_bin(f[b], steps, bin_us, rng)
        ts.append(b * bin_us + t)
        idx.append(p)
    if not ts:
        return np.zeros(0, np.int64), np.zeros(0, np.intp)
    return np.concatenate(ts), np.concatenate(idx)


class FrameSource(EventSource):
    """Frames turned into input events by the rate code, one bin at a time when asked for
    (bin ``b`` is drawn from its own seeded generator, so any window is reproducible)."""

    kind = "input"

    def __init__(self, frames01: np.ndarray, *, steps: int = 1000, bin_us: int = 1_000_000, seed: int = 0,
                 loop: bool = True, description: str = "") -> None:
        self.frames = np.clip(np.asarray(frames01, dtype=np.float64), 0, 1)
        self.steps, self.bin_us, self.seed = int(steps), int(bin_us), int(seed)
        self.n_inputs = self.frames.shape[1]
        self.duration_us = max(len(self.frames), 1) * self.bin_us
        self.loop, self.description = loop, description
        self._cached: tuple[int, np.ndarray, np.ndarray] | None = None

    def _bin(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        if self._cached is None or self._cached[0] != b:
            t, p = _rate_code_bin(self.frames[b], self.steps, self.bin_us, np.random.default_rng([self.seed, b]))
            self._cached = (b, t + b * self.bin_us, p)
        return self._cached[1], self._cached[2]

    def _segment(self, off0, off1):
        ts, ps = [], []
        for b in range(off0 // self.bin_us, min(len(self.frames), -(-off1 // self.bin_us))):
            t, p = self._bin(b)
            lo, hi = np.searchsorted(t, [off0, off1])
            ts.append(t[lo:hi])
            ps.append(p[lo:hi])
        if not ts:
            return np.zeros(0, np.int64), np.zeros(0, np.intp), None, None
        return np.concatenate(ts), np.concatenate(ps), None, None


# --- power -------------------------------------------------------------------------------

class PowerTrace:
    """Replays a recorded Speck2f power trace (tracks x samples x (t_us, watts)), looped."""

    def __init__(self, path: str | Path):
        a = np.load(path, allow_pickle=False)
        if a.ndim != 3 or a.shape[0] != len(SPECK2F_POWER_TRACKS) or a.shape[2] != 2 or a.shape[1] < 1:
            raise DeviceError(f"{path}: power trace must be (5 tracks, samples, (t_us, W)), got {a.shape}")
        self.watts = a[:, :, 1].astype(np.float64)
        self.name = Path(path).name
        self._i = 0

    def reading(self, period_s: float, rate_hz: float = 20.0) -> PowerReading:
        n = max(1, int(round(period_s * rate_hz)))
        cols = (self._i + np.arange(n)) % self.watts.shape[1]
        self._i = int((self._i + n) % self.watts.shape[1])
        means = self.watts[:, cols].mean(axis=1)
        return PowerReading(dict(zip(SPECK2F_POWER_TRACKS, map(float, means))), f"replay:{self.name}")


def fit_power_trace(trace: np.ndarray) -> dict[str, Any]:
    """The constants of :class:`PowerModel` from a recorded trace ``(5 tracks, samples,
    (t_us, W))``: per-second means of each track; the idle total (the mean of the seconds
    within 5 % of the quietest one); the mean and the highest per-second total; and per
    track the least-squares line ``track = intercept + share * total`` over the seconds
    (the shares sum to 1). How :data:`POWER_FIT` was made, and what its test re-checks."""
    t, w = trace[0, :, 0], trace[:, :, 1].astype(np.float64)
    sec = ((t - t[0]) // 1_000_000).astype(np.int64)
    n = int(sec.max()) + 1
    counts = np.bincount(sec, minlength=n)
    keep = counts > 0
    per = np.stack([np.bincount(sec, weights=w[i], minlength=n)[keep] / counts[keep] for i in range(w.shape[0])])
    total = per.sum(axis=0)
    idle = float(total[total <= total.min() * 1.05].mean())
    x = np.vstack([np.ones_like(total), total]).T
    lines = {name: tuple(float(v) for v in np.linalg.lstsq(x, per[i], rcond=None)[0])
             for i, name in enumerate(SPECK2F_POWER_TRACKS)}
    return {"idle_w": idle, "mean_w": float(total.mean()), "max_w": float(total.max()),
            "track_means_w": {name: float(per[i].mean()) for i, name in enumerate(SPECK2F_POWER_TRACKS)},
            "lines": lines}


POWER_FIT: dict[str, Any] = {
    "idle_w": 0.001056, "mean_w": 0.002664, "max_w": 0.005487,
    "track_means_w": {"io": 5.892e-05, "ram": 0.0006053, "logic": 0.001275, "vddd": 8.564e-05, "vdda": 0.0006393},
    "lines": {  # track = intercept + share * total (W)
        "io": (3.543e-05, 0.008817), "ram": (-0.0003349, 0.3529), "logic": (-0.0003512, 0.6103),
        "vddd": (3.042e-05, 0.02073), "vdda": (0.0006202, 0.007172),
    },
}
"""``fit_power_trace`` of ``speck-power/speck2f_lens_localization_power.npy`` (the Speck2f
devkit running LENS localisation on the hexapod, 123 s at 20 Hz), rounded to 4 digits."""

REFERENCE_EVENTS_PER_S = 650.0
"""The input event rate (events per second into the network, after the front end) that the
model maps to the trace's mean power. The trace carries no event counts, so this scale is
an assumption: the software Speck's own demo route averages 648 events/s into its 100-input
map, and the model then gives that route the trace's mean (2.66 mW)."""


@dataclass
class PowerModel:
    """The software Speck's power: a model of Speck2f running LENS, fitted to the recorded
    trace (:data:`POWER_FIT`), for when no trace is replayed (``device.sim.power_trace``).

    What it models: the chip's total power rises linearly from its idle level (1.05 mW,
    the trace's quiet seconds) with the input event rate, reaching the trace's mean total
    (2.66 mW) at :data:`REFERENCE_EVENTS_PER_S` and capped at the trace's busiest second
    (5.49 mW); each track (io, ram, logic, vddd, vdda) takes its least-squares line against
    the total, so at the reference rate the tracks are the trace's per-channel means (io
    0.059, ram 0.61, logic 1.28, vddd 0.086, vdda 0.64 mW) and, as in the trace, ram and
    logic carry the activity while vdda stays near 0.63 mW. What it does not model: the
    trace's noise, the network's size (the fit is of one 49-63-641-class LENS network), a
    map's spike rates beyond the input events, and temperature. Readings say
    ``source = "model"``.
    """

    fit: dict[str, Any] = field(default_factory=lambda: POWER_FIT)
    reference_events_per_s: float = REFERENCE_EVENTS_PER_S

    def total_w(self, events_per_s: float) -> float:
        f = self.fit
        rate = max(0.0, float(events_per_s)) if math.isfinite(events_per_s) else 0.0
        dynamic = (f["mean_w"] - f["idle_w"]) * rate / self.reference_events_per_s
        return min(f["idle_w"] + dynamic, f["max_w"])

    def reading(self, events_per_s: float) -> PowerReading:
        total = self.total_w(events_per_s)
        tracks = {name: max(0.0, a + b * total) for name, (a, b) in self.fit["lines"].items()}
        return PowerReading(tracks, "model")


# --- the software Speck device --------------------------------------------------------------

class SimDevice(Device):
    """The software Speck2f, fed from an :class:`EventSource` and paced in device time.

    Device time starts at 0 when the device opens and runs at ``speed`` x wall time; each
    ``read`` processes the source's events up to the current device time (in slices of at
    most ``chunk_us``), so output spikes arrive as they would from the chip.
    """

    backend = "sim"

    def __init__(self, source: EventSource, *, speed: float = 1.0, chunk_us: int = 100_000,
                 power_trace: str | Path | None = None, clock: Callable[[], float] = time.monotonic,
                 max_read_us: int = 2_000_000):
        if speed <= 0:
            raise DeviceError(f"speed must be > 0, got {speed}")
        self.source = source
        self.speed = float(speed)
        # chunks are whole software-Speck steps (20 ms): a step split across two feeds would
        # be applied as two steps, and the device would then differ from one long feed
        self.chunk_us = int(chunk_us)
        if self.chunk_us % 20_000:
            raise DeviceError(f"chunk_us must be a multiple of the 20 ms chip step, got {chunk_us}")
        self.max_read_us = max(self.chunk_us, int(max_read_us))
        self._clock = clock
        self._t_wall0 = clock()
        self._t_dev = 0  # processed up to here
        self._chip: SoftSpeck | None = None
        self._front: FrontEnd | None = None
        self._power = PowerTrace(power_trace) if power_trace else None
        self._model = PowerModel()
        self._inputs_mark = (0, clock())
        self._inputs = 0  # device-lifetime counters: they survive map swaps (chip resets)
        self._outputs = 0
        self._closed = False
        self._tap: Callable[[np.ndarray], None] | None = None
        self._lead_us = max(self.chunk_us, 1_000_000)  # how far the clock may lead the replay: a bin

    @classmethod
    def open(cls, cfg: "Config") -> "SimDevice":
        """The software Speck on the configured source (``device.sim``)."""
        sim = cfg.device.sim
        if sim.source == "synthetic":
            from lensd.maps import demo

            _, qpath = demo.demo_assets(seed=sim.seed)
            src = source_from_file(qpath, loop=True, description="synthetic demo route")
        elif sim.source == "events":
            src = source_from_file(sim.path, loop=sim.loop, description=f"events {Path(sim.path).name}")
        elif sim.source == "frames":
            from lensd.io import dataset

            frames = dataset.load_frames(sim.path)
            flat = frames.reshape(len(frames), -1) / 255.0
            src = FrameSource(flat, seed=sim.seed, loop=sim.loop, description=f"frames {Path(sim.path).name}")
        else:  # config validation already refuses this
            raise DeviceError(f"unknown sim source {sim.source!r}")
        return cls(src, speed=sim.speed, power_trace=sim.power_trace or None)

    def load_map(self, m: "PlaceMap") -> None:
        inputs = m.shape[0]
        if self.source.kind == "sensor":
            ext = self.source.sensor_extent()
            sw, sh = m.preprocessing.sensor_size
            if ext is not None and (ext[0] > sw or ext[1] > sh):
                raise DeviceMapError(f"map sensor {sw}x{sh} is smaller than the source's events "
                                     f"(they reach {ext[0]}x{ext[1]}: {self.source.description or 'this source'})")
            front = FrontEnd.from_preprocessing(m.preprocessing)
            if front.n_inputs != inputs:
                raise DeviceMapError(f"map input grid {front.input_shape} gives {front.n_inputs} inputs, network has {inputs}")
        else:
            front = None
            if self.source.n_inputs is not None and self.source.n_inputs != inputs:
                raise DeviceMapError(f"the frame source has {self.source.n_inputs} inputs, the map's network {inputs}")
        fit = check_chip_fit(m.chip, m.preprocessing)
        if not fit.fits:
            raise DeviceMapError("map does not fit on Speck2f: " + "; ".join(fit.problems))
        self._front, self._chip = front, SoftSpeck(m.chip)
        self._lead_us = max(self.chunk_us, int(m.preprocessing.bin_us))
        # hot pixels are judged on a running rate across chunks, not per 50 ms chunk (in
        # which any busy edge would look hot)
        hz = m.preprocessing.hot_pixel_hz
        self._hot = HotPixelTracker(tuple(m.preprocessing.sensor_size), hz) if (front is not None and hz) else None

    def _due_us(self) -> int:
        """Device time the pacing asks for: ``speed`` x the wall time since opening."""
        return int((self._clock() - self._t_wall0) * self.speed * 1e6)

    def now_us(self) -> int:
        """The device clock: ``speed`` x wall time, held back to at most one bin (the loaded
        map's, 1 s without one) past what has been replayed. Why: the software camera's
        scene at a wall instant is the one it is replaying then, and what a wall-clock
        pairing needs (positions stamped on the wall clock, the teach's anchor) is that
        scene's device time. A backlog under a bin is delivery latency, caught up by the next
        reads (a chip's events are stamped when they happen and arrive later too); a host
        that cannot sustain ``speed`` (an emulated aarch64, a loaded machine) falls further
        behind, and the nominal clock would then put wall instants seconds past the
        replayed events, further every second. Held so, a position is at most a bin (one
        place) ahead of its scene."""
        return min(self._due_us(), self._t_dev + self._lead_us)

    @property
    def clock_rate(self) -> float:
        return self.speed

    def read(self, timeout_s: float) -> tuple[np.ndarray, int]:
        if self._closed:
            raise DeviceLostError("device closed")
        if self._chip is None and self._tap is None:
            raise DeviceError("no map loaded")
        target = self._due_us()
        if target < self._t_dev + self.chunk_us:
            # less than a chunk is due: wait for one (or the timeout) instead of spinning on
            # slivers of device time
            wait = (self._t_dev + self.chunk_us - target) / (self.speed * 1e6)
            time.sleep(max(0.0, min(timeout_s, wait)))
            target = self._due_us()
        if not self.source.loop and self._t_dev >= self.source.duration_us:
            target = self._t_dev  # a finished recording: time stops
        # at most ``max_read_us`` of device time per call: a device that fell behind (a busy
        # host, a high speed) catches up over several reads instead of gathering the whole
        # backlog in one, so memory stays bounded and the caller keeps control
        target = min(target, self._t_dev + self.max_read_us)
        parts = []
        while self._t_dev < target:
            t1 = min(target, self._t_dev + self.chunk_us)
            try:
                if self._tap is not None:
                    ev = self.source.window_events(self._t_dev, t1)
                    t, a, b = ev["t"], ev["x"], ev["y"]
                else:
                    t, a, b = self.source.window(self._t_dev, t1)
            except EventError as e:  # the recording changed or broke under a streamed source
                raise DeviceLostError(f"event source failed: {e}") from None
            if self._tap is not None:
                self._tap(ev)  # the sensor's events, before the front end (recording); its errors are its own
            if self._chip is None:
                self._t_dev = t1
                continue  # recording only: no network to run
            if self._front is not None and len(t):
                ev = np.empty(len(t), dtype=EVENT_DTYPE)
                ev["t"], ev["x"], ev["y"], ev["p"] = t, a, b, 0
                mask = self._hot.update(ev, t_end=t1) if self._hot is not None else None
                t, idx = self._front(ev, hot_mask=mask) if mask is not None else self._front(ev, duration_us=t1 - self._t_dev)
            else:
                idx = a
            if len(t):
                parts.append(self._chip.feed(t, idx))
                self._inputs += int(len(t))
            self._t_dev = t1
        spikes = np.concatenate(parts) if parts else np.zeros(0, SPIKE_DTYPE)
        self._outputs += int(len(spikes))
        return spikes, self._t_dev

    def set_event_tap(self, tap: Callable[[np.ndarray], None] | None) -> None:
        """Hand each read chunk's sensor events (device time, before the front end) to
        ``tap``; works with or without a map loaded (recording only)."""
        if tap is not None and self.source.kind != "sensor":
            raise DeviceError("the frame source has no sensor events to record (use an event source)")
        self._tap = tap

    @property
    def finished(self) -> bool:
        return not self.source.loop and self._t_dev >= self.source.duration_us

    def power(self) -> PowerReading:
        n0, t0 = self._inputs_mark
        now = self._clock()
        rate = (self._inputs - n0) / max(now - t0, 1e-6) / self.speed  # input events per device second
        self._inputs_mark = (self._inputs, now)
        if self._power is not None:
            return self._power.reading(1.0)
        return self._model.reading(rate)

    def info(self) -> dict:
        return {"backend": "sim", "name": "software Speck2f", "detail": f"{self.source.description}, speed x{self.speed:g}"}

    def stats(self) -> dict:
        return {"input_events": self._inputs, "output_spikes": self._outputs}

    def close(self) -> None:
        self._closed = True
