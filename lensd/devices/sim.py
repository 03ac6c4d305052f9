"""The ``sim`` backend: the software Speck2f fed from a synthetic route, an event file or
frames, paced in device time against the wall clock (``speed`` times real time)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from lensd.chip import SPIKE_DTYPE, SoftSpeck, check_chip_fit
from lensd.devices.base import SPECK2F_POWER_TRACKS, Device, DeviceError, DeviceLostError, DeviceMapError, PowerReading
from lensd.events import EVENT_DTYPE, FrontEnd, HotPixelTracker

if TYPE_CHECKING:
    from lensd.config import Config
    from lensd.mapfile import PlaceMap


# --- event sources for the software Speck -------------------------------------------------

@dataclass
class EventSource:
    """Input events for the software Speck, either sensor events (through the front end)
    or input-index events already at the network input (frames turned into events).

    ``duration_us`` is one pass; with ``loop`` the source repeats, shifted in time.
    """

    t: np.ndarray  # int64 µs, sorted
    x: np.ndarray | None = None  # sensor events: x, y (uint16)
    y: np.ndarray | None = None
    idx: np.ndarray | None = None  # or input indices directly
    duration_us: int = 0
    loop: bool = True
    description: str = ""
    n_inputs: int | None = None

    p: np.ndarray | None = None  # sensor events: polarity (uint8), if the source has it

    def sensor_extent(self) -> tuple[int, int] | None:
        """(width, height) the sensor events need at least; None for input-index sources."""
        if self.x is None or self.y is None:
            return None
        ext = getattr(self, "_extent", None)
        if ext is None:
            ext = (int(self.x.max()) + 1 if len(self.x) else 0, int(self.y.max()) + 1 if len(self.y) else 0)
            object.__setattr__(self, "_extent", ext)
        return ext

    def window(self, t0: int, t1: int):
        """Events in [t0, t1) of the (looped) stream, with times in stream time."""
        t, a, b, _ = self._window(t0, t1, False)
        return t, a, b

    def window_events(self, t0: int, t1: int) -> np.ndarray:
        """The sensor events in [t0, t1) of the (looped) stream as EVENT_DTYPE (stream time)."""
        if self.idx is not None:
            raise ValueError("a frame source has no sensor events")
        t, x, y, p = self._window(t0, t1, True)
        ev = np.empty(len(t), dtype=EVENT_DTYPE)
        ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, p
        return ev

    def _window(self, t0: int, t1: int, with_p: bool):
        out_t, out_a, out_b, out_p = [], [], [], []
        d = max(self.duration_us, 1)
        start = t0
        while start < t1:
            lap, off0 = divmod(start, d)
            if lap > 0 and not self.loop:
                break
            off1 = min(d, off0 + (t1 - start))
            a, b = np.searchsorted(self.t, [off0, off1])
            out_t.append(self.t[a:b] + lap * d)
            if self.idx is not None:
                out_a.append(self.idx[a:b])
            else:
                out_a.append(self.x[a:b])
                out_b.append(self.y[a:b])
                if with_p:
                    out_p.append(self.p[a:b] if self.p is not None else np.zeros(b - a, np.uint8))
            start += off1 - off0
        t = np.concatenate(out_t) if out_t else np.zeros(0, np.int64)
        p = (np.concatenate(out_p) if out_p else np.zeros(0, np.uint8)) if with_p else None
        if self.idx is not None:
            return t, (np.concatenate(out_a) if out_a else np.zeros(0, np.int64)), None, None
        return (t, np.concatenate(out_a) if out_a else np.zeros(0, np.uint16),
                np.concatenate(out_b) if out_b else np.zeros(0, np.uint16), p)


def source_from_events(ev: np.ndarray, loop: bool = True, description: str = "") -> EventSource:
    # start device time at the recording's first whole second, so its bins stay its bins
    t0 = (int(ev["t"][0]) // 1_000_000) * 1_000_000 if len(ev) else 0
    t = ev["t"].astype(np.int64) - t0
    dur = int(t[-1]) + 1 if len(t) else 1
    dur = int(np.ceil(dur / 1_000_000) * 1_000_000)  # whole bins, so laps keep bins aligned
    return EventSource(t=t, x=ev["x"], y=ev["y"], p=ev["p"], duration_us=dur, loop=loop, description=description)


def rate_coded_events(frames01: np.ndarray, steps: int = 1000, bin_us: int = 1_000_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Frames (N, I) of intensities in [0, 1] -> input events by the paper's rate code.

    In each of ``steps`` steps per bin (1 ms for 1000 steps in 1 s) every pixel spikes with
    probability equal to its intensity. Returns (t µs, input index), time-sorted.
    """
    f = np.clip(np.asarray(frames01, dtype=np.float64), 0, 1)
    n, i_ = f.shape
    rng = np.random.default_rng(seed)
    ts, idx = [], []
    dt = bin_us // steps
    for b in range(n):  # one bin at a time keeps memory at steps x inputs
        hit = rng.random((steps, i_)) < f[b]
        s, p = np.nonzero(hit)
        ts.append(b * bin_us + s.astype(np.int64) * dt)
        idx.append(p)
    return np.concatenate(ts), np.concatenate(idx)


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


@dataclass
class PowerModel:
    """A simple power model of Speck2f running LENS, for when no trace is given.

    Static power per track (the means of the recorded hexapod trace, ~2.6 mW in all) plus
    a per-event energy on the logic track for synaptic operations. Approximate by design:
    the message says ``source = "model"``.
    """

    static_w: dict[str, float] = field(default_factory=lambda: {
        "io": 0.00038, "ram": 0.00029, "logic": 0.00070, "vddd": 0.00093, "vdda": 0.00035})
    joules_per_sop: float = 1.2e-11

    def reading(self, synops_per_s: float) -> PowerReading:
        tracks = dict(self.static_w)
        tracks["logic"] += self.joules_per_sop * synops_per_s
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
                 power_trace: str | Path | None = None, clock: Callable[[], float] = time.monotonic):
        if speed <= 0:
            raise DeviceError(f"speed must be > 0, got {speed}")
        self.source = source
        self.speed = float(speed)
        # chunks are whole software-Speck steps (20 ms): a step split across two feeds would
        # be applied as two steps, and the device would then differ from one long feed
        self.chunk_us = int(chunk_us)
        if self.chunk_us % 20_000:
            raise DeviceError(f"chunk_us must be a multiple of the 20 ms chip step, got {chunk_us}")
        self._clock = clock
        self._t_wall0 = clock()
        self._t_dev = 0  # processed up to here
        self._chip: SoftSpeck | None = None
        self._front: FrontEnd | None = None
        self._power = PowerTrace(power_trace) if power_trace else None
        self._model = PowerModel()
        self._synops = 0
        self._synops_mark = (0, clock())
        self._inputs = 0  # device-lifetime counters: they survive map swaps (chip resets)
        self._outputs = 0
        self._closed = False
        self._tap: Callable[[np.ndarray], None] | None = None

    @classmethod
    def open(cls, cfg: "Config") -> "SimDevice":
        """The software Speck on the configured source (``device.sim``)."""
        from lensd.events import read_events

        sim = cfg.device.sim
        if sim.source == "synthetic":
            from lensd import demo

            _, qpath = demo.demo_assets(seed=sim.seed)
            src = source_from_events(read_events(qpath), loop=True, description="synthetic demo route")
        elif sim.source == "events":
            src = source_from_events(read_events(sim.path), loop=sim.loop, description=f"events {Path(sim.path).name}")
        elif sim.source == "frames":
            from lensd import dataset

            frames = dataset.load_frames(sim.path)
            flat = frames.reshape(len(frames), -1) / 255.0
            t, idx = rate_coded_events(flat, seed=sim.seed)
            src = EventSource(t=t, idx=idx, duration_us=len(frames) * 1_000_000, loop=sim.loop,
                              description=f"frames {Path(sim.path).name}", n_inputs=flat.shape[1])
        else:  # config validation already refuses this
            raise DeviceError(f"unknown sim source {sim.source!r}")
        return cls(src, speed=sim.speed, power_trace=sim.power_trace or None)

    def load_map(self, m: "PlaceMap") -> None:
        inputs = m.shape[0]
        if self.source.idx is None:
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
        # hot pixels are judged on a running rate across chunks, not per 50 ms chunk (in
        # which any busy edge would look hot)
        hz = m.preprocessing.hot_pixel_hz
        self._hot = HotPixelTracker(tuple(m.preprocessing.sensor_size), hz) if (front is not None and hz) else None

    def now_us(self) -> int:
        return int((self._clock() - self._t_wall0) * self.speed * 1e6)

    def read(self, timeout_s: float) -> tuple[np.ndarray, int]:
        if self._closed:
            raise DeviceLostError("device closed")
        if self._chip is None and self._tap is None:
            raise DeviceError("no map loaded")
        target = self.now_us()
        if target < self._t_dev + self.chunk_us:
            # less than a chunk is due: wait for one (or the timeout) instead of spinning on
            # slivers of device time
            wait = (self._t_dev + self.chunk_us - target) / (self.speed * 1e6)
            time.sleep(max(0.0, min(timeout_s, wait)))
            target = self.now_us()
        if not self.source.loop and self._t_dev >= self.source.duration_us:
            target = self._t_dev  # a finished recording: time stops
        parts = []
        while self._t_dev < target:
            t1 = min(target, self._t_dev + self.chunk_us)
            if self._tap is not None:
                ev = self.source.window_events(self._t_dev, t1)
                self._tap(ev)  # the sensor's events, before the front end (recording)
                t, a, b = ev["t"], ev["x"], ev["y"]
            else:
                t, a, b = self.source.window(self._t_dev, t1)
            if self._chip is None:
                pass  # recording only: no network to run
            elif self._front is not None and len(t):
                ev = np.empty(len(t), dtype=EVENT_DTYPE)
                ev["t"], ev["x"], ev["y"], ev["p"] = t, a, b, 0
                mask = self._hot.update(ev, t_end=t1) if self._hot is not None else None
                t, idx = self._front(ev, hot_mask=mask) if mask is not None else self._front(ev, duration_us=t1 - self._t_dev)
            else:
                idx = a
            if len(t) and self._chip is not None:
                parts.append(self._chip.feed(t, idx))
                self._synops += int(len(t)) * self._chip.chip.shape[1]
                self._inputs += int(len(t))
            self._t_dev = t1
        spikes = np.concatenate(parts) if parts else np.zeros(0, SPIKE_DTYPE)
        self._synops += int(len(spikes))
        self._outputs += int(len(spikes))
        return spikes, self._t_dev

    def set_event_tap(self, tap: Callable[[np.ndarray], None] | None) -> None:
        """Hand each read chunk's sensor events (device time, before the front end) to
        ``tap``; works with or without a map loaded (recording only)."""
        if tap is not None and self.source.idx is not None:
            raise DeviceError("the frame source has no sensor events to record (use an event source)")
        self._tap = tap

    @property
    def finished(self) -> bool:
        return not self.source.loop and self._t_dev >= self.source.duration_us

    def power(self) -> PowerReading:
        n0, t0 = self._synops_mark
        now = self._clock()
        rate = (self._synops - n0) / max(now - t0, 1e-6) / self.speed  # per device second
        self._synops_mark = (self._synops, now)
        if self._power is not None:
            return self._power.reading(1.0)
        return self._model.reading(rate)

    def info(self) -> dict:
        return {"backend": "sim", "name": "software Speck2f", "detail": f"{self.source.description}, speed x{self.speed:g}"}

    def stats(self) -> dict:
        return {"input_events": self._inputs, "output_spikes": self._outputs}

    def close(self) -> None:
        self._closed = True
