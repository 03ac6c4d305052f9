"""The Speck2f's DVS front end: sensor events to network-input events, as the chip does it.

Hot-pixel mute, polarity merge, the region of interest and the stride-k selection, each a
per-pixel decision, folded into one lookup table (:class:`FrontEnd`); the settings are a
map's :class:`Preprocessing`, so the front end a map was trained through is the one it
runs through.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lensd.core.events import EventError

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


@dataclass(frozen=True)
class Preprocessing:
    """How sensor events become network inputs.

    Sensor (width, height); the region of interest as the chip takes it (origin and
    inclusive cut, both (x, y)); the stride-k centre-pixel selection with the one non-zero
    weight at ``pixel`` (x, y) inside each k x k block; the bin length. For data already at
    input size (the 7x7 Brisbane frames) the sensor is the input and stride is 1.
    """

    sensor_size: tuple[int, int] = (128, 128)
    roi_origin: tuple[int, int] = (23, 0)
    roi_cut: tuple[int, int] = (102, 79)
    stride: int = 8
    pixel: tuple[int, int] = (3, 3)
    bin_us: int = 1_000_000
    hot_pixel_hz: float | None = None  # mute a pixel above this event rate; None = off

    @property
    def roi_size(self) -> tuple[int, int]:
        return (self.roi_cut[0] - self.roi_origin[0] + 1, self.roi_cut[1] - self.roi_origin[1] + 1)

    @property
    def input_shape(self) -> tuple[int, int]:
        """(width, height) of the selected input grid."""
        w, h = self.roi_size
        return (w // self.stride, h // self.stride)



class FrontEnd:
    """The Speck DVS front end: hot-pixel mute -> polarity merge -> ROI -> stride select.

    Every stage is a per-pixel decision (the hot-pixel one is made from the whole call's
    counts first, as the chip measures before it mutes), so the chain collapses into one
    lookup table from sensor pixel to input index (-1 = dropped).  That is both exact and
    the fastest thing numpy can do: one multiply-add, one gather, one compress.

    Its settings are one :class:`Preprocessing` (``FrontEnd(pre)``), or that class's
    fields given by name (``FrontEnd(stride=4)``: the others at their defaults).
    """

    __slots__ = ("preprocessing", "_lut")

    def __init__(self, preprocessing: Preprocessing | None = None, /, **fields) -> None:
        if preprocessing is not None and fields:
            raise TypeError("give a Preprocessing or its fields, not both")
        p = preprocessing if preprocessing is not None else Preprocessing(**fields)
        self.preprocessing = Preprocessing(  # JSON gives lists: the lookups below want tuples
            sensor_size=tuple(p.sensor_size), roi_origin=tuple(p.roi_origin), roi_cut=tuple(p.roi_cut),
            stride=int(p.stride), pixel=tuple(p.pixel), bin_us=int(p.bin_us), hot_pixel_hz=p.hot_pixel_hz)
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
        return cls(p)

    def __repr__(self) -> str:
        return f"FrontEnd({self.preprocessing!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, FrontEnd) and other.preprocessing == self.preprocessing

    __hash__ = None  # type: ignore[assignment]

    sensor_size = property(lambda self: self.preprocessing.sensor_size)
    roi_origin = property(lambda self: self.preprocessing.roi_origin)
    roi_cut = property(lambda self: self.preprocessing.roi_cut)
    stride = property(lambda self: self.preprocessing.stride)
    pixel = property(lambda self: self.preprocessing.pixel)
    bin_us = property(lambda self: self.preprocessing.bin_us)
    hot_pixel_hz = property(lambda self: self.preprocessing.hot_pixel_hz)
    roi_size = property(lambda self: self.preprocessing.roi_size)
    input_shape = property(lambda self: self.preprocessing.input_shape,
                           doc="(width, height) of the selected input grid (frames are (height, width))")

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
