"""A deterministic synthetic route: a textured street, driven twice, seen by a DVS.

Where no Speck is attached (CI, laptops) lensd still has to map and localise on events
that behave like real ones: counts that scale with speed, parallax, sensor noise, a hot
pixel or two.  This module makes them from a seed, with numpy only.

World.  A side-looking camera drives along a straight street (along-track coordinate
``s`` in metres).  To its left, at fixed perpendicular distances, stand three layers:
near objects (poles, hedges, boxes at 4 m), building facades with windows (12 m) and a
distant skyline (60 m), over a textured ground plane with a kerb.  Every layer is a set of
1-D profiles over its own along-track coordinate ``u`` (height, tone, window columns), so
a frame is composed from per-column lookups and per-row comparisons: no 2-D textures,
which is what makes rendering a 16k-pixel image per time step cheap.  Image column ``c``
sees layer ``l`` at ``u = s + (D_l - d) * tan(theta_c + heading)`` (``d`` = lateral
offset towards the facades), row ``r`` at height ``v = h + (D_l - d) * tan(elevation_r +
pitch)``; the painter's algorithm (far to near, each layer only above the ground) gives
occlusion and parallax.  Rendering treats the street as straight; the place positions
(``Traverse.place_positions``) follow a gently curving centreline so that maps get real
looking (x, y) coordinates.

Sensor.  The standard log-intensity DVS model: each pixel keeps a reference log
intensity and emits one ON/OFF event per contrast threshold ``C_px`` crossed (several per
step if need be, the reference moving by ``C_px`` each), ``C_px ~ N(contrast,
contrast_sigma)`` per pixel; at most ``step_us // refractory_us`` events per pixel per
step; plus Poisson background activity (per-pixel rates log-normally spread around
``noise_hz``) and ``hot_pixels`` pixels firing at ``hot_pixel_rate_hz``.  Both drives
use one camera: the same threshold mismatch, noise rates and hot pixels, fresh noise.

Time step trade-off.  Frames are rendered every ``step_us`` (default 10 ms) and event
times are interpolated linearly between a pixel's two samples at the exact level
crossings.  A 1-2 ms step would resolve fast texture better but costs 5-10x the time;
at 10 ms the nearest texture (ground at ~2.6 m, 8 m/s) moves ~3 px per step, so the
ground texture is band-limited (smoothed) to keep it from aliasing, and the counts per
1 s bin - what LENS maps from - are unaffected.  Sub-step timing is approximate; the
refractory period is enforced only as a per-step cap.

Difficulty (default config, seed 0): ~107k events/s; on the 10x10 input frames single-
frame SAD finds the right place (+-2) for ~40% of queries (chance ~3%) - speed changes
scale the counts, offsets shift the view - while a 10-frame sequence matcher gets ~78%.
"""
from __future__ import annotations

import json
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from lensd.core.events import EVENT_DTYPE, empty_events
from lensd.core.frontend import FrontEnd
from lensd.io.eventfiles import write_events_npz
from lensd.io.frames import write_png_gray
from lensd.io.mapfile import Preprocessing

# Counts per selected input pixel per 1 s bin -> 8-bit grey: min(255, count * FRAME_SCALE).
# 8 puts the default route's 99th percentile (~29 events) near 232, like the Brisbane
# frames' (~237); under 1% of pixels saturate.
FRAME_SCALE = 8
QUERY_PROFILES = ("random", "steady", "stop-and-go", "speed-change", "steady-hard", "legged", "changed")


@dataclass(frozen=True)
class RouteConfig:
    """Everything that decides a synthetic route; the same config gives the same bytes."""

    seed: int = 0
    duration_s: float = 180.0  # mapping traverse; the query drives the same length
    sensor_size: tuple[int, int] = (128, 128)
    step_us: int = 10_000
    bin_us: int = 1_000_000
    # motion
    speed_range_mps: tuple[float, float] = (3.0, 8.0)
    speed_knot_s: float = 8.0  # a new random target speed every this many seconds
    reference_stops: int = 1
    query_stops: int = 2
    stop_s: float = 3.0
    # How the query is driven (the mapping traverse keeps its random profile unless steady):
    # "random" (speed targets in speed_range_mps, query_stops stops), "steady" (both drives at
    # one constant speed, no stops), "stop-and-go" (the random profile with a stop every
    # ~stop_every_s), "speed-change" (alternating half and double the reference's mean speed
    # every speed_change_s, no stops), "steady-hard" (steady, the query seen from further off
    # the reference's line, turned further, in lower scene contrast and with more sensor noise:
    # the teach pace repeated with low single-bin confidence), "legged" (both drives at the
    # same mean pace, which oscillates with a gait of ``gait_hz`` and wanders with a random
    # jitter, the camera pitching with each stride; no stops), "changed" (both drives at one
    # constant speed through a street that changed between them: objects moved, facades lit
    # differently, windows lit or dark; the teach pace repeated on another day).
    query_profile: str = "random"
    stop_every_s: float = 15.0
    speed_change_s: float = 12.0
    # "steady-hard": the query's lateral offset, heading offset, scene contrast and noise rate
    hard_lateral_offset_m: float = 0.8
    hard_heading_offset_deg: float = 3.0
    hard_scene_contrast: float = 0.45
    hard_noise_hz: float = 5.0
    # "legged": stride frequency (per drive within +-20 %), the pace's oscillation with it
    # (fraction of the mean), the pace's slow random jitter (fraction, ~2 s correlation), pitch
    gait_hz: float = 1.7
    gait_pace_amp: float = 0.3
    gait_jitter: float = 0.25
    gait_pitch_deg: float = 1.5
    # "changed": the fraction of near objects moved (each one removed with this probability,
    # as many new ones drawn), each facade's tone shift (std, log intensity), the fraction of
    # facades whose windows swap lit and dark, and the skyline's tone shift (std)
    changed_near_fraction: float = 0.5
    changed_facade_tone: float = 0.35
    changed_window_flip: float = 0.3
    changed_far_tone: float = 0.15
    lateral_offset_m: float = 0.4  # query relative to reference, towards the facades
    lateral_wobble_m: float = 0.1
    heading_offset_deg: float = 1.5  # query relative to reference
    heading_wobble_deg: float = 0.5
    pitch_wobble_deg: float = 0.3
    # camera
    fov_deg: float = 60.0
    camera_height_m: float = 1.5
    # world
    depths_m: tuple[float, float, float] = (4.0, 12.0, 60.0)  # near, facades, skyline
    kerb_m: float = 3.0
    route_curvature: float = 0.004  # 1/m, std of the (smooth) curvature for place positions
    # sensor
    contrast: float = 0.2
    scene_contrast: float = 0.6  # scales every log-intensity difference of the world
    contrast_sigma: float = 0.03
    refractory_us: int = 500
    noise_hz: float = 2.0
    hot_pixels: int = 2
    hot_pixel_rate_hz: float = 300.0
    # ground truth
    gt_tolerance_m: float = 0.0

    def to_json(self) -> dict:
        """Every field, but a profile's own settings only for that profile (so the configs,
        and the cache keys hashed from them, of the other profiles stay as they were)."""
        d = asdict(self)
        for prefix, profile in (("hard_", "steady-hard"), ("gait_", "legged"), ("changed_", "changed")):
            if self.query_profile != profile:
                d = {k: v for k, v in d.items() if not k.startswith(prefix)}
        return d


@dataclass
class Traverse:
    """One drive along the route: its events and where the camera was at each 1 s bin."""

    events: np.ndarray = field(repr=False)  # EVENT_DTYPE, sorted
    place_positions: np.ndarray  # (n_places, 2) float64, camera (x, y) metres at bin centres
    s_at_bin: np.ndarray  # (n_places,) along-track position at bin centres
    duration_us: int
    speed_mps: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # per step
    # where the camera was, every POSITION_STEPS steps: (n, 3) t seconds, x, y metres (the
    # odometry a robot would log beside its events; see :func:`positions_csv`)
    positions: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 3)))

    @property
    def n_places(self) -> int:
        return int(self.s_at_bin.shape[0])


@dataclass
class RoutePair:
    """A mapping traverse, a localisation traverse and which places match."""

    reference: Traverse
    query: Traverse
    ground_truth: np.ndarray  # (n_query, n_ref) float64, 1 = same place (queries x references)
    config: RouteConfig


# ----------------------------------------------------------------------------------------
# World
# ----------------------------------------------------------------------------------------


@dataclass
class World:
    """1-D along-track profiles of every layer, sampled every ``du`` metres from ``u0``."""

    u0: float
    du: float
    depths: tuple[float, float, float]
    kerb_m: float
    far_height: np.ndarray
    far_tone: np.ndarray
    mid_height: np.ndarray  # 0 in the gaps between buildings
    mid_tone: np.ndarray
    mid_window: np.ndarray  # window tone offset inside a window column, 0 elsewhere
    near_height: np.ndarray  # 0 where there is no near object
    near_tone: np.ndarray
    ground_tone: np.ndarray
    floor_m: float = 3.2
    window_band: tuple[float, float] = (0.3, 0.8)  # of each floor
    floor_gain: np.ndarray = field(default_factory=lambda: np.ones(16, np.float32))
    sky: float = 1.2


def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing (sigma in samples), edge-padded."""
    if sigma <= 0:
        return x
    r = int(3 * sigma) + 1
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    return np.convolve(np.pad(x, r, mode="edge"), k, mode="valid")


def _noise(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """Smoothed white noise of unit standard deviation (correlation length ~ sigma samples)."""
    x = _smooth(rng.standard_normal(n), sigma)
    return x / max(float(x.std()), 1e-12)


def _segments(rng: np.random.Generator, n: int, du: float, length_fn, gap_fn, p_gap: float):
    """Random consecutive segments covering n samples: (start, stop, is_gap) lists."""
    out, i = [], 0
    while i < n:
        gap = rng.random() < p_gap
        w = max(1, int((gap_fn() if gap else length_fn()) / du))
        out.append((i, min(n, i + w), gap))
        i += w
    return out


def _place_near_object(rng: np.random.Generator, near_h: np.ndarray, near_tone: np.ndarray, i: int,
                       du: float) -> float:
    """Draw one near object (pole, hedge, box) starting at sample ``i``; its width in metres."""
    n = near_h.size
    kind = rng.random()
    if kind < 0.6:  # pole
        w, h, tone = rng.uniform(0.1, 0.3), rng.uniform(3, 7), rng.normal(-1.0, 0.3)
    elif kind < 0.85:  # hedge: textured
        w, h, tone = rng.uniform(2, 6), rng.uniform(0.8, 1.6), rng.normal(-0.6, 0.2)
    else:  # box, sign, bus shelter
        w, h, tone = rng.uniform(0.6, 2.0), rng.uniform(1.0, 2.5), rng.normal(0.3, 0.5)
    j = min(n, i + max(1, int(w / du)))
    near_h[i:j] = h
    near_tone[i:j] = tone
    if 0.6 <= kind < 0.85:
        near_tone[i:j] += 0.3 * _noise(rng, j - i, 3)
    return w


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of every run of True in ``mask``."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def change_world(world: World, config: RouteConfig, rng: np.random.Generator) -> World:
    """The same street on another day (the ``changed`` profile's query): a fraction of the
    near objects gone and as many new ones elsewhere, each facade lit differently (a tone
    shift per building), some facades' windows swapped between lit and dark, the skyline's
    tone shifted. Geometry that does not move (facades, ground, skyline heights) stays."""
    near_h, near_tone = world.near_height.copy(), world.near_tone.copy()
    objects = _runs(near_h > 0)
    moved = [ab for ab in objects if rng.random() < config.changed_near_fraction]
    for a, b in moved:
        near_h[a:b] = 0.0
        near_tone[a:b] = 0.0
    for i in rng.integers(0, near_h.size, len(moved)):
        _place_near_object(rng, near_h, near_tone, int(i), world.du)
    mid_tone, mid_win = world.mid_tone.copy(), world.mid_window.copy()
    for a, b in _runs(world.mid_height > 0):
        mid_tone[a:b] += rng.normal(0.0, config.changed_facade_tone)
        if rng.random() < config.changed_window_flip:
            mid_win[a:b] = -mid_win[a:b]
    far_tone = (world.far_tone + config.changed_far_tone * _noise(rng, world.far_tone.size, 300)).astype(np.float32)
    return replace(world, near_height=near_h, near_tone=near_tone, mid_tone=mid_tone.astype(np.float32),
                   mid_window=mid_win.astype(np.float32), far_tone=far_tone)


def make_world(length_m: float, config: RouteConfig, rng: np.random.Generator) -> World:
    """A street ``length_m`` long plus enough margin for the widest view of the far layer."""
    du = 0.02
    half_fov = math.radians(config.fov_deg / 2 + 3 * config.heading_wobble_deg + abs(config.heading_offset_deg))
    margin = max(config.depths_m[2], _GROUND_MAX_M) * math.tan(half_fov) + 20.0
    u0 = -margin
    n = int((length_m + 2 * margin) / du) + 1

    # Skyline: smooth hills and distant blocks, darker than the sky.
    far_h = _smooth(np.repeat(rng.uniform(4, 25, n // 500 + 2), 500)[:n], 80)
    far_tone = (-0.3 + 0.15 * _noise(rng, n, 300)).astype(np.float32)

    # Facades: buildings of random width, height and tone, with gaps, and window columns.
    mid_h = np.zeros(n, np.float32)
    mid_tone = np.zeros(n, np.float32)
    mid_win = np.zeros(n, np.float32)
    for a, b, gap in _segments(rng, n, du, lambda: rng.uniform(6, 25), lambda: rng.uniform(3, 12), 0.3):
        if gap:
            continue
        mid_h[a:b] = rng.uniform(4, 18)
        tone = rng.normal(0.0, 0.4)
        shade = np.linspace(0, rng.normal(0, 0.15), b - a)  # a little light falloff
        mid_tone[a:b] = tone + shade
        if rng.random() < 0.85:
            period = rng.uniform(1.5, 3.5)
            frac = rng.uniform(0.3, 0.6)
            uu = np.arange(b - a) * du
            phase = (uu / period) % 1.0
            col_id = (uu // period).astype(int)
            sign = -1.0 if rng.random() < 0.6 else 1.0  # dark glass or lit windows
            col_tone = sign * rng.uniform(0.4, 1.0, col_id.max() + 1)
            mid_win[a:b] = np.where(phase < frac, col_tone[col_id], 0.0)

    # Near objects: poles, hedges and boxes.
    near_h = np.zeros(n, np.float32)
    near_tone = np.zeros(n, np.float32)
    u = 0.0
    while True:
        u += rng.exponential(9.0)
        i = int(u / du)
        if i >= n:
            break
        u += _place_near_object(rng, near_h, near_tone, i, du)

    # Ground: paving slabs with joints, band-limited so a 10 ms step does not alias.
    slab = rng.uniform(0.5, 1.0)
    joints = ((np.arange(n) * du) % slab < 0.04).astype(np.float64)
    ground = -0.2 - 0.5 * joints + 0.15 * _noise(rng, n, 10)
    ground = _smooth(ground, 2.5)

    floor_gain = rng.uniform(0.5, 1.2, 16).astype(np.float32)
    return World(
        u0=u0,
        du=du,
        depths=tuple(config.depths_m),
        kerb_m=config.kerb_m,
        far_height=far_h.astype(np.float32),
        far_tone=far_tone,
        mid_height=mid_h,
        mid_tone=mid_tone,
        mid_window=mid_win,
        near_height=near_h,
        near_tone=near_tone,
        ground_tone=ground.astype(np.float32),
        floor_gain=floor_gain,
    )


@dataclass
class Camera:
    """Pinhole geometry: tan of each column's azimuth and each row's elevation."""

    sensor_size: tuple[int, int]
    fov_deg: float
    height_m: float

    @property
    def focal_px(self) -> float:
        return (self.sensor_size[0] / 2) / math.tan(math.radians(self.fov_deg) / 2)

    def column_angles(self) -> np.ndarray:
        w = self.sensor_size[0]
        return np.arctan((np.arange(w) - (w - 1) / 2) / self.focal_px)

    def row_elevations(self) -> np.ndarray:
        h = self.sensor_size[1]
        return ((h - 1) / 2 - np.arange(h)) / self.focal_px


_GROUND_MAX_M = 100.0


def render(world: World, cam: Camera, s, d, heading, pitch) -> np.ndarray:
    """Log-intensity frames (B, height, width) float32 for B camera poses.

    ``s`` along-track, ``d`` lateral offset towards the facades (m), ``heading`` and
    ``pitch`` (rad), each a (B,) array.
    """
    s, d, heading, pitch = (np.asarray(a, dtype=np.float64) for a in (s, d, heading, pitch))
    tan_az = np.tan(cam.column_angles()[None, :] + heading[:, None]).astype(np.float32)  # (B, W)
    el = (cam.row_elevations()[None, :] + pitch[:, None]).astype(np.float32)  # (B, H)
    b, w = tan_az.shape
    h = el.shape[1]
    hc = np.float32(cam.height_m)
    inv_du = np.float32(1.0 / world.du)
    s_px = ((s - world.u0) / world.du).astype(np.float32)  # camera s in texture samples

    def columns(depth: float) -> tuple[np.ndarray, np.ndarray]:
        """Texture index per (step, column) and height per (step, row) on one layer;
        heights below the ground become +inf so one comparison tests 0 <= v < H."""
        dist = (depth - d).astype(np.float32)[:, None]
        idx = (s_px[:, None] + (dist * inv_du) * tan_az).astype(np.int32)
        v = hc + dist * el
        v[v < 0] = np.inf
        return idx, v

    # Background: sky above the horizon, ground below.  Rows that are below the horizon
    # in some steps only see the ground beyond 100 m there, which the skyline (at least
    # 4 m high at 60 m) always paints over, so no per-step mask is needed.
    img = np.empty((b, h, w), np.float32)
    below = (el < 0).any(axis=0)
    r0 = int(np.argmax(below)) if below.any() else h
    img[:, :r0, :] = (world.sky + 0.6 * el[:, :r0])[:, :, None]
    if r0 < h:
        depth_g = np.minimum(hc / np.maximum(-el[:, r0:], np.float32(1e-6)), np.float32(_GROUND_MAX_M))
        ug = (depth_g * inv_du)[:, :, None] * tan_az[:, None, :]
        ug += s_px[:, None, None]
        g = img[:, r0:, :]
        np.take(world.ground_tone, ug.astype(np.int32), out=g, mode="clip")
        g += np.where(depth_g > (world.kerb_m - d[:, None]), 0.25, -0.15).astype(np.float32)[:, :, None]

    d_near, d_mid, d_far = world.depths
    # Far skyline.
    i, v = columns(d_far)
    occ = v[:, :, None] < world.far_height.take(i, mode="clip")[:, None, :]
    np.copyto(img, world.far_tone.take(i, mode="clip")[:, None, :], where=occ)

    # Facades with windows: window columns (per u) x window bands of each floor (per v).
    i, v = columns(d_mid)
    fl = np.where(np.isfinite(v), v, 0) / np.float32(world.floor_m)
    floor_i = np.minimum(fl.astype(np.int32), world.floor_gain.size - 1)
    frac = fl - np.floor(fl)
    a0, a1 = world.window_band
    band = ((frac > a0) & (frac < a1) & (v > 0.8) & np.isfinite(v)) * world.floor_gain[floor_i]  # (B, H)
    face = band[:, :, None] * world.mid_window.take(i, mode="clip")[:, None, :]
    face += world.mid_tone.take(i, mode="clip")[:, None, :]
    occ = v[:, :, None] < world.mid_height.take(i, mode="clip")[:, None, :]
    np.copyto(img, face, where=occ)

    # Near objects.
    i, v = columns(d_near)
    occ = v[:, :, None] < world.near_height.take(i, mode="clip")[:, None, :]
    np.copyto(img, world.near_tone.take(i, mode="clip")[:, None, :], where=occ)
    return img


# ----------------------------------------------------------------------------------------
# Sensor
# ----------------------------------------------------------------------------------------


class DvsSensor:
    """Per-pixel log-intensity DVS model, fed blocks of frames in time order.

    State is one reference per pixel, kept in units of that pixel's own threshold, so one
    step is two array operations: ``n = trunc(X - ref)``, ``ref += n``.
    """

    def __init__(
        self,
        sensor_size: tuple[int, int],
        rng: np.random.Generator,
        *,
        contrast: float = 0.2,
        contrast_sigma: float = 0.03,
        refractory_us: int = 500,
        step_us: int = 10_000,
        gain: float = 1.0,
    ) -> None:
        self.sensor_size = tuple(sensor_size)
        w, h = self.sensor_size
        c = np.clip(rng.normal(contrast, contrast_sigma, w * h), 0.25 * contrast, None)
        self.inv_c = (gain / c).astype(np.float32)  # gain: scene contrast, log I -> gain*log I
        self.step_us = int(step_us)
        self.max_per_step = max(1, self.step_us // max(int(refractory_us), 1))
        self._ref: np.ndarray | None = None  # (P,) reference, threshold units
        self._last: np.ndarray | None = None  # (P,) last sample, threshold units

    def process(self, log_frames: np.ndarray, t0_us: int) -> np.ndarray:
        """Events for frames sampled at ``t0_us + k * step_us`` (k = 0..B-1), sorted.

        Successive calls must continue the same sample clock.  The first frame ever seen
        only sets the references.  Times are interpolated at the level crossings between
        consecutive samples, so they fall in ``[t0_us - step_us, t0_us + (B-1)*step_us)``.
        """
        t, pix, on = self.crossings(log_frames, t0_us)
        return _assemble(t, pix, on, self.sensor_size[0], t0_us)

    def crossings(self, log_frames: np.ndarray, t0_us: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like :meth:`process` but unsorted columns (t int64, flat pixel, ON bool)."""
        b = log_frames.shape[0]
        step = self.step_us
        x = log_frames.reshape(b, -1) * self.inv_c  # (B, P) threshold units
        n_pix = x.shape[1]
        t_first = int(t0_us)
        if self._ref is None:
            self._ref = x[0].copy()
            self._last = x[0].copy()
            x = x[1:]
            b -= 1
            t_first += step
        if b == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, bool)
        ref = np.empty((b + 1, n_pix), np.float32)  # ref[k] = reference before sample k
        ref[0] = self._ref
        n = np.empty((b, n_pix), np.float32)
        for k in range(b):
            np.subtract(x[k], ref[k], out=n[k])
            np.trunc(n[k], out=n[k])
            np.add(ref[k], n[k], out=ref[k + 1])
        last = self._last
        self._ref = ref[b].copy()
        self._last = x[-1].copy()

        flat = np.flatnonzero(n != 0)
        if flat.size == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, bool)
        nv = n.ravel()[flat]
        count = np.abs(nv)
        multi = count > 1
        if multi.any():
            # A pixel-step crossing several levels emits one event per level, the j-th
            # (1-based) at crossing j - or at ceil(j * count / emit) when the refractory
            # cap thins the burst.  Expanding them first keeps the rest one-per-event.
            emit = np.minimum(count, self.max_per_step).astype(np.int64)
            rep = np.repeat(np.arange(flat.size), emit)
            starts = np.cumsum(emit) - emit
            q = (np.arange(rep.size) - starts[rep] + 1).astype(np.float32)
            capped = np.flatnonzero(emit[rep] < count[rep])
            if capped.size:
                jc = q[capped].astype(np.int64)
                cnt = count[rep[capped]].astype(np.int64)
                q[capped] = -((-jc * cnt) // emit[rep[capped]])
            flat, nv = flat[rep], nv[rep]
        else:
            q = np.float32(1.0)
        kk = flat // n_pix
        pp = (flat - kk * n_pix).astype(np.int32)
        x1 = x.ravel()[flat]
        x0 = np.where(kk > 0, x.ravel()[np.maximum(flat - n_pix, 0)], last[pp])
        on = nv > 0
        sign = np.where(on, np.float32(1.0), np.float32(-1.0))
        frac = (ref.ravel()[flat] + sign * q - x0) / (x1 - x0)
        np.clip(frac, 0.0, 1.0, out=frac)
        # Sample k of this call is at t_first + k*step; its crossings lie in the step before.
        offset = np.minimum((frac * step).astype(np.int64), step - 1)
        t = kk * step
        t += offset
        t += t_first - step
        return t, pp, on


def _assemble(t: np.ndarray, pix: np.ndarray, on: np.ndarray, width: int, t_base: int) -> np.ndarray:
    """Columns -> a time-sorted EVENT_DTYPE array (stable)."""
    order = _time_order(t - (int(t.min()) if t.size else t_base))
    ev = np.empty(t.size, EVENT_DTYPE)
    ev["t"] = t[order]
    y, x = np.divmod(pix[order].astype(np.int32), np.int32(width))
    ev["x"] = x
    ev["y"] = y
    ev["p"] = on[order]
    return ev


def _time_order(t_rel: np.ndarray) -> np.ndarray:
    """Stable argsort of non-negative times, as two 16-bit radix passes when they fit in 32
    bits (a 1 s block does) - about 2.5x numpy's stable sort of int64."""
    if t_rel.size == 0 or int(t_rel.max()) >= 2**32:
        return np.argsort(t_rel, kind="stable")
    lo = (t_rel & 0xFFFF).astype(np.uint16)
    hi = (t_rel >> 16).astype(np.uint16)
    o = np.argsort(lo, kind="stable")
    return o[np.argsort(hi[o], kind="stable")]


def _noise_columns(rng: np.random.Generator, t0_us: int, t1_us: int, pixel_rates_hz: np.ndarray):
    """Poisson counts per pixel, uniform times, fair-coin polarity (unsorted columns)."""
    counts = rng.poisson(pixel_rates_hz * ((t1_us - t0_us) * 1e-6))
    pix = np.repeat(np.arange(pixel_rates_hz.size, dtype=np.int32), counts)
    n = pix.size
    return rng.integers(t0_us, max(t1_us, t0_us + 1), n), pix, rng.random(n) < 0.5


def noise_events(
    rng: np.random.Generator,
    t0_us: int,
    t1_us: int,
    pixel_rates_hz: np.ndarray,
    sensor_size: tuple[int, int],
) -> np.ndarray:
    """Poisson background activity on [t0, t1): per-pixel rates (P,), random polarity."""
    t, pix, on = _noise_columns(rng, t0_us, t1_us, pixel_rates_hz)
    return _assemble(t, pix, on, sensor_size[0], t0_us)


# ----------------------------------------------------------------------------------------
# Motion and traverses
# ----------------------------------------------------------------------------------------


@dataclass
class Motion:
    """Camera pose at every step: along-track s, lateral d (m), heading, pitch (rad)."""

    s: np.ndarray
    d: np.ndarray
    heading: np.ndarray
    pitch: np.ndarray
    speed: np.ndarray
    step_us: int


def _wobble(rng: np.random.Generator, n: int, dt: float, amp: float, periods=(7.0, 19.0, 43.0)) -> np.ndarray:
    """A smooth quasi-periodic wobble of RMS about ``amp``: a few random sinusoids."""
    if amp == 0 or n == 0:
        return np.zeros(n)
    t = np.arange(n) * dt
    out = np.zeros(n)
    for p in periods:
        out += np.sin(2 * np.pi * t / (p * rng.uniform(0.8, 1.25)) + rng.uniform(0, 2 * np.pi))
    return amp * out / math.sqrt(len(periods) / 2)


def speed_profile(
    rng: np.random.Generator, n_steps: int, config: RouteConfig, n_stops: int, *, stops_within_m: float | None = None
) -> np.ndarray:
    """Speeds (m/s) per step: random targets every ``speed_knot_s``, smoothed, with stops.

    Stops are spread over the middle of the drive - of the first ``stops_within_m``
    metres if given (a query profile is generated longer than it will be driven).
    """
    dt = config.step_us * 1e-6
    lo, hi = config.speed_range_mps
    knot = max(1, int(config.speed_knot_s / dt))
    n_knots = n_steps // knot + 2
    v = np.interp(np.arange(n_steps), np.arange(n_knots) * knot, rng.uniform(lo, hi, n_knots))
    v = _smooth(v, 1.0 / dt)  # ~1 s acceleration
    if n_stops and n_steps > 0:
        ramp = max(1, int(1.5 / dt))
        hold = int(config.stop_s / dt)
        env = np.ones(n_steps)
        span = n_steps
        if stops_within_m is not None:
            span = min(n_steps, int(np.searchsorted(np.cumsum(v * dt), stops_within_m)) + 1)
        # Stops spread over the middle of the drive, each at a random spot in its slot;
        # slowing down only delays arrival, so every stop happens before the end.
        slots = np.linspace(0.1, 0.9, n_stops + 1)
        for a, b in zip(slots[:-1], slots[1:]):
            c = int(rng.uniform(a, b) * span)
            prof = np.concatenate([np.linspace(1, 0, ramp), np.zeros(hold), np.linspace(0, 1, ramp)])
            lo_i = max(0, c - ramp)
            seg = prof[: max(0, min(n_steps, lo_i + prof.size) - lo_i)]
            env[lo_i : lo_i + seg.size] = np.minimum(env[lo_i : lo_i + seg.size], seg)
        v = v * env
    return np.clip(v, 0.0, None)


def legged_speed(rng: np.random.Generator, n_steps: int, config: RouteConfig) -> tuple[np.ndarray, float]:
    """A legged robot's along-track speed per step and its stride frequency: the mean pace
    ``mean(speed_range_mps)`` oscillating with the gait (``gait_pace_amp``) times a slow
    random jitter (``gait_jitter``, correlation ~2 s); never below 10 % of the mean."""
    dt = config.step_us * 1e-6
    v0 = float(np.mean(config.speed_range_mps))
    f = config.gait_hz * rng.uniform(0.8, 1.2)
    t = np.arange(n_steps) * dt
    gait = 1.0 + config.gait_pace_amp * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    jitter = 1.0 + config.gait_jitter * _noise(rng, n_steps, 2.0 / dt) if n_steps else np.ones(0)
    return np.clip(v0 * gait * jitter, 0.1 * v0, None), f


def _motion(rng: np.random.Generator, speed: np.ndarray, config: RouteConfig, query: bool) -> Motion:
    dt = config.step_us * 1e-6
    n = speed.size
    s = np.concatenate([[0.0], np.cumsum(speed[:-1] * dt)]) if n else np.zeros(0)
    d0 = config.lateral_offset_m if query else 0.0
    h0 = math.radians(config.heading_offset_deg) if query else 0.0
    return Motion(
        s=s,
        d=d0 + _wobble(rng, n, dt, config.lateral_wobble_m),
        heading=h0 + _wobble(rng, n, dt, math.radians(config.heading_wobble_deg)),
        pitch=_wobble(rng, n, dt, math.radians(config.pitch_wobble_deg), periods=(1.3, 3.1, 5.3)),
        speed=speed,
        step_us=config.step_us,
    )


def simulate(
    world: World,
    motion: Motion,
    config: RouteConfig,
    rng: np.random.Generator,
    *,
    camera_rng: np.random.Generator | None = None,
    block_steps: int = 100,
    on_block: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """Render the motion through the world and return the sorted DVS + noise events.

    ``camera_rng`` draws the sensor's fixed pattern (threshold mismatch, per-pixel noise
    rates, hot pixels): pass generators from one seed to drive the same camera twice.
    ``rng`` draws everything that differs from run to run (the noise events).
    ``on_block(done, total)`` is called after each block of ``block_steps`` steps (progress).
    """
    cam = Camera(tuple(config.sensor_size), config.fov_deg, config.camera_height_m)
    camera_rng = rng if camera_rng is None else camera_rng
    sensor = DvsSensor(
        cam.sensor_size,
        camera_rng,
        contrast=config.contrast,
        contrast_sigma=config.contrast_sigma,
        refractory_us=config.refractory_us,
        step_us=config.step_us,
        gain=config.scene_contrast,
    )
    w, h = cam.sensor_size
    n_pix = w * h
    rates = camera_rng.lognormal(0.0, 0.5, n_pix)
    rates *= config.noise_hz * n_pix / rates.sum()  # mean rate = noise_hz
    hot = camera_rng.choice(n_pix, size=min(config.hot_pixels, n_pix), replace=False)
    rates[hot] = config.hot_pixel_rate_hz
    n = motion.s.size
    step = config.step_us
    chunks = []
    for a in range(0, n, block_steps):
        stop = min(n, a + block_steps)
        frames = render(world, cam, motion.s[a:stop], motion.d[a:stop], motion.heading[a:stop], motion.pitch[a:stop])
        t, pix, on = sensor.crossings(frames, a * step)
        # DVS events of this block lie in [(a-1)*step, (stop-1)*step); noise covers the
        # same span, and the last block runs on to the end of the traverse.
        t_lo = (a - 1) * step if a else 0
        t_hi = n * step if stop == n else (stop - 1) * step
        tn, pn, on_n = _noise_columns(rng, t_lo, t_hi, rates)
        chunks.append(
            _assemble(np.concatenate([t, tn]), np.concatenate([pix, pn]), np.concatenate([on, on_n]), w, t_lo)
        )
        if on_block is not None:
            on_block(a // block_steps + 1, -(-n // block_steps))
    return np.concatenate(chunks) if chunks else empty_events()


def _gait_pitch(motion: Motion, f_hz: float, config: RouteConfig, rng: np.random.Generator) -> None:
    """Add the stride's pitch to a legged drive's camera (in place)."""
    t = np.arange(motion.s.size) * (config.step_us * 1e-6)
    motion.pitch = motion.pitch + math.radians(config.gait_pitch_deg) * np.sin(2 * np.pi * f_hz * t + rng.uniform(0, 2 * np.pi))


def _centreline(config: RouteConfig, rng: np.random.Generator, length_m: float):
    """Smooth 2-D route for place positions: s -> (x, y) and the left normal."""
    ds = 0.5
    n = int(length_m / ds) + 3
    kappa = config.route_curvature * _noise(rng, n, 100 / ds)
    phi = np.cumsum(kappa) * ds
    x = np.concatenate([[0.0], np.cumsum(np.cos(phi[:-1]) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(phi[:-1]) * ds)])
    return np.arange(n) * ds, x, y, phi


POSITION_STEPS = 10  # a position every 10 steps (100 ms at the default 10 ms step)


def _xy(line, s: np.ndarray, d: np.ndarray) -> np.ndarray:
    s_grid, x, y, phi = line
    px = np.interp(s, s_grid, x) - np.sin(np.interp(s, s_grid, phi)) * d
    py = np.interp(s, s_grid, y) + np.cos(np.interp(s, s_grid, phi)) * d
    return np.column_stack([px, py])


def _traverse(events: np.ndarray, motion: Motion, config: RouteConfig, line, n_bins: int) -> Traverse:
    steps_per_bin = config.bin_us // config.step_us
    centre = np.clip((np.arange(n_bins) * steps_per_bin + steps_per_bin // 2), 0, motion.s.size - 1)
    s_bin = motion.s[centre]
    d_bin = motion.d[centre]
    k = np.arange(0, motion.s.size, POSITION_STEPS)
    track = np.column_stack([k * config.step_us / 1e6, _xy(line, motion.s[k], motion.d[k])])
    return Traverse(
        events=events,
        place_positions=_xy(line, s_bin, d_bin),
        s_at_bin=s_bin,
        duration_us=n_bins * config.bin_us,
        speed_mps=motion.speed,
        positions=track,
    )


def positions_csv(traverse: Traverse) -> str:
    """The traverse's positions as ``t,x,y`` CSV (t seconds on the events' clock, metres),
    the format ``lensd train/eval --positions`` read."""
    rows = ["t,x,y"] + [f"{t:.3f},{x:.4f},{y:.4f}" for t, x, y in traverse.positions]
    return "\n".join(rows) + "\n"


def ground_truth(s_query: np.ndarray, s_ref: np.ndarray, tolerance_m: float = 0.0) -> np.ndarray:
    """(n_query, n_ref) float64: 1 at each query's nearest reference place, and at every
    reference place within ``tolerance_m`` of it."""
    dist = np.abs(s_query[:, None] - s_ref[None, :])
    gt = (dist <= tolerance_m).astype(np.float64)
    if s_ref.size:
        gt[np.arange(s_query.size), np.argmin(dist, axis=1)] = 1.0
    return gt


def generate_route(config: RouteConfig = RouteConfig(), *, workers: int = 2,
                   progress: Callable[[int, int, str], None] | None = None) -> RoutePair:
    """A mapping and a localisation traverse of one synthetic street (deterministic).

    ``workers`` > 1 simulates the two traverses in threads (numpy releases the GIL in
    the heavy array work); each has its own generators, so the bytes do not depend on it.
    ``progress(done, total, "route")`` reports rendered blocks of both traverses together
    (called from the worker threads, one at a time).
    """
    if config.bin_us % config.step_us:
        raise ValueError("bin_us must be a multiple of step_us")
    if config.query_profile not in QUERY_PROFILES:
        raise ValueError(f"query_profile must be one of {QUERY_PROFILES}, got {config.query_profile!r}")
    root = np.random.SeedSequence(config.seed)
    s_world, s_ref, s_query, s_line, s_noise_ref, s_noise_q, s_camera = root.spawn(7)
    r_world, r_ref, r_query, r_line = (np.random.default_rng(x) for x in (s_world, s_ref, s_query, s_line))
    dt = config.step_us * 1e-6
    steps_per_bin = config.bin_us // config.step_us
    n_ref_bins = max(1, int(round(config.duration_s * 1e6 / config.bin_us)))
    n_ref = n_ref_bins * steps_per_bin
    profile = config.query_profile
    if profile in ("steady", "steady-hard", "changed"):
        v_ref = np.full(n_ref, float(np.mean(config.speed_range_mps)))
    elif profile == "legged":
        v_ref, f_ref = legged_speed(r_ref, n_ref, config)
    else:
        v_ref = speed_profile(r_ref, n_ref, config, config.reference_stops)
    m_ref = _motion(r_ref, v_ref, config, query=False)
    if profile == "legged":
        _gait_pitch(m_ref, f_ref, config, r_ref)
    length = float(m_ref.s[-1] + v_ref[-1] * dt)

    # The query drives the same length at its own pace (in whole bins).
    lo = max(config.speed_range_mps[0], 0.5)
    n_stops = config.query_stops
    if profile == "stop-and-go":
        n_stops = max(n_stops, int(config.duration_s // max(config.stop_every_s, 1.0)))
    if profile == "speed-change":
        lo = max(0.5 * float(np.mean(v_ref)), 0.5)
        n_stops = 0
    if profile == "legged":
        lo = max(0.1 * float(np.mean(v_ref)), 0.5)
        n_stops = 0
    q_config = config
    if profile == "steady-hard":
        q_config = replace(config, lateral_offset_m=config.hard_lateral_offset_m,
                           heading_offset_deg=config.hard_heading_offset_deg,
                           scene_contrast=config.hard_scene_contrast, noise_hz=config.hard_noise_hz)
    n_max = int((length / lo + n_stops * (config.stop_s + 3.0) + 2) / dt) + steps_per_bin
    if profile in ("steady", "steady-hard", "changed"):
        v_q = np.full(n_max, float(v_ref[0]))
    elif profile == "legged":
        v_q, f_q = legged_speed(r_query, n_max, config)
    elif profile == "speed-change":
        seg = max(1, int(config.speed_change_s / dt))
        factor = np.where((np.arange(n_max) // seg) % 2 == 0, 0.5, 2.0)
        v_q = np.clip(_smooth(float(np.mean(v_ref)) * factor, 1.0 / dt), lo, None)
    else:
        v_q = speed_profile(r_query, n_max, config, n_stops, stops_within_m=length)
    s_q = np.cumsum(v_q * dt)
    steps = int(np.searchsorted(s_q, length)) + 1  # steps until the route's end is reached
    n_q_bins = min(max(1, -(-steps // steps_per_bin)), n_max // steps_per_bin)
    n_q = n_q_bins * steps_per_bin
    m_q = _motion(r_query, v_q[:n_q], q_config, query=True)
    if profile == "legged":
        _gait_pitch(m_q, f_q, config, r_query)

    world = make_world(max(length, float(m_q.s[-1])) + 10.0, config, r_world)
    line = _centreline(config, r_line, max(length, float(m_q.s[-1])) + 20.0)
    # The changed street draws from its own generator (spawned after the others: the other
    # profiles' bytes stay as they were).
    q_world = change_world(world, config, np.random.default_rng(root.spawn(1)[0])) if profile == "changed" else world
    # One camera, two drives: the same fixed pattern, fresh noise.
    jobs = [(m_ref, s_noise_ref, config, world), (m_q, s_noise_q, q_config, q_world)]
    block = 100
    total = sum(-(-m.s.size // block) for m, _, _, _ in jobs)
    done = [0]
    lock = threading.Lock()

    def tick(_i: int, _n: int) -> None:
        with lock:
            done[0] += 1
            progress(done[0], total, "route")

    def run(job) -> np.ndarray:
        motion, noise_seed, cfg, wld = job
        rng, cam_rng = np.random.default_rng(noise_seed), np.random.default_rng(s_camera)
        return simulate(wld, motion, cfg, rng, camera_rng=cam_rng, block_steps=block,
                        on_block=tick if progress is not None else None)

    if workers > 1:
        with ThreadPoolExecutor(max_workers=min(workers, 2)) as pool:
            ev_ref, ev_q = pool.map(run, jobs)
    else:
        ev_ref, ev_q = map(run, jobs)
    ref = _traverse(ev_ref, m_ref, config, line, n_ref_bins)
    qry = _traverse(ev_q, m_q, config, line, n_q_bins)
    return RoutePair(ref, qry, ground_truth(qry.s_at_bin, ref.s_at_bin, config.gt_tolerance_m), config)


# ----------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------


def input_frames(traverse: Traverse, config: RouteConfig, front_end: FrontEnd | None = None) -> np.ndarray:
    """(n_places, H_in, W_in) int32 counts on the front end's input grid, one per bin."""
    if front_end is None:
        p = Preprocessing(sensor_size=tuple(config.sensor_size), bin_us=config.bin_us)
        front_end = FrontEnd.from_preprocessing(p)
    fe = front_end
    return fe.frames(traverse.events, config.bin_us, t0=0, n_bins=traverse.n_places)


def counts_to_uint8(counts: np.ndarray, scale: float = FRAME_SCALE) -> np.ndarray:
    """Saturating ``min(255, count * scale)`` as uint8."""
    return np.minimum(np.asarray(counts, dtype=np.float64) * scale, 255).astype(np.uint8)


def write_route(pair: RoutePair, outdir: str | Path, *, frame_scale: float = FRAME_SCALE,
                progress: Callable[[int, int, str], None] | None = None) -> Path:
    """Write a route as a dataset directory, laid out like Brisbane-Event-VPR::

        route.json             config, frame scale, sizes
        reference.npz query.npz        events (key 'events')
        reference/ query/      images_00000.png ... (10x10 input-grid counts, 8-bit)
        reference.csv query.csv        Image_name,index
        reference_positions.csv query_positions.csv   t,x,y every 100 ms (odometry)
        ground_truth.npy       (n_query, n_ref), queries x references
        places.csv             index,x,y of the reference places

    ``progress(done, total, "frames")`` counts the PNG frames written.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = pair.config
    n_frames = pair.reference.n_places + pair.query.n_places
    written = 0
    for name, trav in (("reference", pair.reference), ("query", pair.query)):
        write_events_npz(out / f"{name}.npz", trav.events)
        frames = counts_to_uint8(input_frames(trav, cfg), frame_scale)
        (out / name).mkdir(exist_ok=True)
        rows = ["Image_name,index"]
        for k, fr in enumerate(frames):
            fname = f"images_{k:05d}.png"
            write_png_gray(out / name / fname, fr)
            rows.append(f"{fname},{k}")
            written += 1
            if progress is not None:
                progress(written, n_frames, "frames")
        (out / f"{name}.csv").write_text("\n".join(rows) + "\n")
        (out / f"{name}_positions.csv").write_text(positions_csv(trav))
    np.save(out / "ground_truth.npy", pair.ground_truth)
    pos = pair.reference.place_positions
    lines = ["index,x,y"] + [f"{k},{x:.3f},{y:.3f}" for k, (x, y) in enumerate(pos)]
    (out / "places.csv").write_text("\n".join(lines) + "\n")
    meta = {
        "config": cfg.to_json(),
        "frame_scale": frame_scale,
        "frame_encoding": "uint8 = min(255, events_per_bin_at_selected_pixel * frame_scale)",
        "n_reference": pair.reference.n_places,
        "n_query": pair.query.n_places,
        "reference_events": int(pair.reference.events.size),
        "query_events": int(pair.query.events.size),
    }
    (out / "route.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out
