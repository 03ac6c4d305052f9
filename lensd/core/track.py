"""The pose track: a Kalman filter over place estimates, with an honest uncertainty.

Pure: arrays and numbers in, a :class:`Pose` out, no I/O. The daemon feeds it one bin at a
time (``lensd.pose/1`` on the bus) and ``lensd eval --track`` runs it over a query sequence.

State
    Position ``s`` along the route and velocity ``v`` — metres and metres per second where
    every place of the map has an (x, y) position (``s`` is then the arc length of the
    polyline through the places), else place indices and places per second. Constant
    velocity, driven by white acceleration noise (``process_noise``, in places per s²: a
    place is one bin of the mapping traverse, so the setting does not depend on the route's
    scale; converted to metres with the map's mean place spacing).

Measurements
    Each place estimate is a measurement of ``s`` at the place's own position. Its variance
    comes from the match quality, by a model fitted on data (:data:`NOISE_MODEL`, fitted by
    ``tools/fit_track_noise.py``): an estimate is right (within a few places) with
    probability ``pi`` = logistic of the margin and the bin's spike count, each relative to
    its running median in this run, and of the sequence length; a right estimate is off by
    ``sigma`` places (rms); a wrong one lies anywhere on the route. The update is the
    moment-matched posterior of that two-way mixture (probabilistic data association with
    one candidate): the Kalman step scaled by ``beta``, the probability that the estimate
    is right given its quality *and* where it lies, and a covariance that includes the
    spread between "right" and "wrong" — so a doubtful estimate moves the track little and
    says so in the uncertainty. Relative features are what make the model carry over
    between routes: a margin means nothing by itself (it scales with the map, the numerics
    and L), a margin twice this run's usual one does. Successive answers of a sequence
    matcher over L bins share L-1 of them, so their errors are not independent: the
    covariance counts each estimate's noise ``bins ** overlap`` times (the Joseph form with
    that noise; the gain stays the filter's own), so that the reported uncertainty does not
    shrink by evidence counted L times. ``overlap`` and the default process noise were
    chosen by the same tool, on the same routes, for the best worst-case Recall@1 gain.

Gating and states
    ``initialising`` (after a start, a reset or a map swap) -> ``tracking`` once
    ``init_bins`` consecutive estimates lie on one line (each within ``gate_sigma`` of it,
    at most ``max_speed`` places per second) — the filter starts from that line. While
    tracking, an estimate whose Mahalanobis distance to the prediction exceeds
    ``gate_sigma`` is gated out (reported, not used); when the place estimate's best match is
    gated, the other top-k candidates are tried, nearest first (nearest-neighbour data
    association). No accepted estimate for ``lost_after_s`` — repeated gating or no
    estimates at all — gives ``lost``: no position is reported, and the filter starts again
    from the next consistent run, as after a reset.

Re-seeding
    An initial pose from outside (ROS's ``/initialpose``: RViz's "2D Pose Estimate") is
    put on the route by :func:`seed_from_pose` — the nearest point of the polyline through
    the places, the pose's (x, y) covariance projected on the route's direction there —
    and refused when it lies further than a given distance from the route or the map has
    no positions. :meth:`Tracker.request_seed` hands it over from any thread; the next
    :meth:`Tracker.update` starts the filter there (velocity 0, as uncertain as at a
    start) before it gates and uses that bin's estimate as any other (``seeded`` is that
    bin's reason when it has no estimate).

Loops
    A map whose ``matching["loop"]`` is true is a closed route: the end joins the start, so
    positions are taken modulo the route length and innovations wrap.

filterpy 2.0.0 does not reshape ``z`` when ``H`` is passed to ``update`` (1.4.5 did): a
measurement of the wrong shape broadcasts and corrupts the state. Every measurement here is
a ``(dim_z, 1)`` column beside a ``(dim_x, 1)`` state; tests/test_track.py checks the result
against a hand-written Kalman update.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np

from lensd.errors import missing_package

STATES = ("initialising", "tracking", "lost")
#: why a bin's measurement was or was not used (``Pose.reason``)
REASONS = ("accepted", "gated", "no_estimate", "collecting", "initialised", "seeded")


# --- the measurement noise model --------------------------------------------------------


@dataclass(frozen=True)
class NoiseModel:
    """P(an estimate is right) and the error of a right one, from its match quality.

    ``pi = logistic(bias + w_margin·log(margin/median margin) + w_spikes·log(spikes/median
    spikes) + w_length·log(bins))``; ``sigma``: rms error of right estimates, places.
    """

    bias: float
    w_margin: float
    w_spikes: float
    w_length: float
    sigma: float
    inlier_places: float  # what "right" meant in the fit: |error| <= this many places
    overlap: float = 0.0  # an estimate over b bins counts its noise b**overlap times in the covariance
    fitted_on: str = ""

    def inlier_probability(self, margin_ratio: float, spike_ratio: float, bins: int) -> float:
        z = (self.bias + self.w_margin * math.log(max(margin_ratio, 1e-3))
             + self.w_spikes * math.log(max(spike_ratio, 1e-3)) + self.w_length * math.log(max(bins, 1)))
        return 1.0 / (1.0 + math.exp(-max(min(z, 30.0), -30.0)))


#: Fitted by ``python tools/fit_track_noise.py`` (synthetic routes, seeds 1 and 2, 180 s;
#: sequence lengths 1, 2, 4, 8, 16, 30; the diagonal online matcher, chip numerics) when the
#: demo maps it trains were STDP maps; on today's template demo maps the tool fits another
#: model (docs/accuracy.md, "Pose track"). The evaluation routes (Brisbane, synthetic seed 0)
#: were not used. Re-run the tool to refit.
NOISE_MODEL = NoiseModel(bias=-0.502, w_margin=0.685, w_spikes=0.054, w_length=0.462, sigma=1.180, inlier_places=3,
                         overlap=0.75, fitted_on="synthetic seeds 1 and 2, 180 s, L 1,2,4,8,16,30")

PI_FLOOR = 0.02  # a measurement never counts for less than 2 % of a right one's weight


class QualityNormaliser:
    """Running medians of the margin and the spike count over the last ``window`` estimates,
    so that each estimate's quality is judged against this run's usual one."""

    def __init__(self, window: int = 200):
        self.margins: deque[float] = deque(maxlen=window)
        self.spikes: deque[float] = deque(maxlen=window)

    def ratios(self, margin: float, spikes: float) -> tuple[float, float]:
        """(margin / median margin, spikes / median spikes), then remember this estimate."""
        self.margins.append(max(float(margin), 0.0))
        self.spikes.append(max(float(spikes), 0.0))
        mm = float(np.median(self.margins))
        ms = float(np.median(self.spikes))
        return (max(margin, 0.0) / mm if mm > 0 else 1.0, max(spikes, 0.0) / ms if ms > 0 else 1.0)

    def reset(self) -> None:
        self.margins.clear()
        self.spikes.clear()


# --- the route ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Route:
    """Where the places lie along the route.

    ``s[i]``: place i's along-route coordinate (metres of polyline where every place has a
    position, else ``i``); ``length``: the coordinate span — for a loop the period,
    including the closing segment from the last place back to the first.
    """

    s: np.ndarray
    xy: np.ndarray | None
    loop: bool
    length: float

    @property
    def units(self) -> str:
        return "m" if self.xy is not None else "places"

    @property
    def n_places(self) -> int:
        return len(self.s)

    @property
    def spacing(self) -> float:
        """Mean distance between neighbouring places (1 in places)."""
        gaps = self.n_places if self.loop else max(self.n_places - 1, 1)
        return max(self.length / gaps, 1e-9) if self.xy is not None else 1.0

    @classmethod
    def from_places(cls, positions: Sequence[Sequence[float] | None], loop: bool = False) -> "Route":
        n = len(positions)
        if n < 1:
            raise ValueError("a route needs at least one place")
        if all(p is not None for p in positions) and n >= 2:
            xy = np.asarray(positions, dtype=np.float64).reshape(n, 2)
            step = np.hypot(*np.diff(xy, axis=0).T)
            s = np.concatenate([[0.0], np.cumsum(step)])
            length = float(s[-1] + (np.hypot(*(xy[0] - xy[-1])) if loop else 0.0))
            if length > 0 and np.isfinite(length):
                if loop and length <= s[-1]:  # last place on top of the first: one mean step closes it
                    length = float(s[-1] * n / max(n - 1, 1))
                return cls(s, xy, bool(loop), length)
        return cls(np.arange(n, dtype=np.float64), None, bool(loop), float(n if loop else max(n - 1, 0)))

    @classmethod
    def from_map(cls, m) -> "Route":
        """The route of a :class:`lensd.io.mapfile.PlaceMap`: its places' positions, and a loop
        when ``matching["loop"]`` is ``true`` (anything else, e.g. the string "yes", is not)."""
        from lensd.core.experiences import place_list

        return cls.from_places([p.position for p in place_list(m)], loop=m.matching.get("loop") is True)

    def nearest(self, x: float, y: float) -> tuple[float, float, float]:
        """(s, distance, heading) of the point of the route nearest to (x, y): the foot of
        the perpendicular on the polyline through the places (its closing segment on a
        loop), ``heading`` the segment's direction. ValueError without positions."""
        if self.xy is None:
            raise ValueError("the map's places have no positions")
        xy = np.vstack([self.xy, self.xy[:1]]) if self.loop else self.xy
        sp = np.append(self.s, self.length) if self.loop else self.s
        if len(xy) == 1:
            return 0.0, float(math.hypot(x - xy[0, 0], y - xy[0, 1])), 0.0
        a, b = xy[:-1], xy[1:]
        d = b - a
        seg2 = np.einsum("ij,ij->i", d, d)
        p = np.array([x, y], dtype=np.float64)
        f = np.where(seg2 > 1e-18, np.einsum("ij,ij->i", p - a, d) / np.maximum(seg2, 1e-18), 0.0)
        f = np.clip(f, 0.0, 1.0)
        foot = a + f[:, None] * d
        dist = np.hypot(*(foot - p).T)
        i = int(np.argmin(dist))  # the first of equals: the earliest pass of the route
        seg = math.sqrt(float(seg2[i]))
        s = float(sp[i] + f[i] * seg)
        heading = float(math.atan2(d[i, 1], d[i, 0])) if seg > 1e-9 else 0.0
        return self.normalise(s), float(dist[i]), heading

    def local_spacing(self, place: int) -> float:
        """Distance per place around ``place`` (metres; 1 in places), over +-2 neighbours so
        that a stop while mapping (places on top of each other) does not make it zero."""
        if self.xy is None:
            return 1.0
        n = self.n_places
        lo, hi = max(place - 2, 0), min(place + 2, n - 1)
        local = (self.s[hi] - self.s[lo]) / max(hi - lo, 1)
        return max(local, 0.25 * self.spacing)

    def wrap(self, d: float) -> float:
        """A difference of coordinates, wrapped to (-length/2, length/2] on a loop."""
        if not self.loop or self.length <= 0:
            return d
        return d - self.length * math.floor(d / self.length + 0.5)

    def normalise(self, s: float) -> float:
        return s % self.length if self.loop and self.length > 0 else s

    def place_at(self, s: float) -> float:
        """The fractional place index at coordinate ``s`` (42.3: 30 % of the way to 43)."""
        n = self.n_places
        if n == 1:
            return 0.0
        if self.loop:
            s = self.normalise(s)
            sp = np.append(self.s, self.length)
            return float(np.interp(s, sp, np.arange(n + 1)) % n)
        if self.xy is None:
            return float(min(max(s, 0.0), n - 1))
        # places at one spot (a stop while mapping) give flat runs of s: take the run's middle
        lo = np.searchsorted(self.s, s, side="left")
        hi = np.searchsorted(self.s, s, side="right")
        if hi > lo:
            return float((lo + hi - 1) / 2)
        return float(np.interp(s, self.s, np.arange(n)))

    def heading_variance(self, s: float, var_s: float) -> float:
        """How uncertain the route's direction at ``s`` is (rad²): its circular spread over
        where the robot may be — Gaussian weights at ``s`` ± 0, 1, 2 σ, with σ² the
        along-route variance plus one place spacing² (the polyline's own direction is only
        known to within a segment). Small on a straight, large near a corner."""
        sigma = math.sqrt(max(var_s, 0.0) + self.spacing ** 2)
        at0 = self.pose_at(s)
        if at0 is None:
            return float("nan")
        th0 = at0[2]
        num = den = 0.0
        for k in (-2, -1, 0, 1, 2):
            at = self.pose_at(s + k * sigma)
            w = math.exp(-0.5 * k * k)
            d = math.atan2(math.sin(at[2] - th0), math.cos(at[2] - th0))
            num += w * d * d
            den += w
        return num / den

    def pose_at(self, s: float) -> tuple[float, float, float] | None:
        """(x, y, heading of the route's direction) at coordinate ``s``, None without positions."""
        if self.xy is None:
            return None
        xy = np.vstack([self.xy, self.xy[:1]]) if self.loop else self.xy
        sp = np.append(self.s, self.length) if self.loop else self.s
        s = self.normalise(s)
        s = min(max(s, sp[0]), sp[-1])
        i = int(np.clip(np.searchsorted(sp, s, side="right") - 1, 0, len(sp) - 2))
        j = i + 1
        while j < len(sp) - 1 and sp[j] - sp[i] <= 1e-9:  # skip places on top of each other
            j += 1
        seg = sp[j] - sp[i]
        f = 0.0 if seg <= 1e-9 else (s - sp[i]) / seg
        p = xy[i] + f * (xy[j] - xy[i])
        d = xy[j] - xy[i]
        return float(p[0]), float(p[1]), float(math.atan2(d[1], d[0])) if seg > 1e-9 else 0.0


# --- re-seeding from an outside pose (/initialpose) -----------------------------------------


class SeedRefused(ValueError):
    """An outside pose that cannot seed the track (says why)."""


@dataclass(frozen=True)
class Seed:
    """Where an outside pose puts the track: ``s`` along the route (metres) with variance
    ``var_s`` (m²); ``distance_m`` from the pose to the route; ``place`` the fractional place."""

    s: float
    var_s: float
    distance_m: float
    place: float


def seed_from_pose(route: Route, x: float, y: float, cov_xy: Sequence[float], max_distance_m: float) -> Seed:
    """The :class:`Seed` of a pose (x, y, its 2x2 covariance row-major) on ``route``.
    The along-route variance is ``u' C u`` with ``u`` the route's direction at the nearest
    point (at least (0.01 of a place spacing)², so that a zero covariance does not pin the
    filter). SeedRefused when the map has no positions or the pose is further than
    ``max_distance_m`` from the route."""
    if route.xy is None:
        raise SeedRefused("the map's places have no positions, so a pose in metres cannot be put on the route")
    if not (math.isfinite(x) and math.isfinite(y)):
        raise SeedRefused("the pose is not finite")
    s, dist, heading = route.nearest(float(x), float(y))
    if dist > max_distance_m:
        raise SeedRefused(f"the pose ({x:.2f}, {y:.2f}) is {dist:.1f} m from the route (more than {max_distance_m:g} m)")
    c = [float(v) for v in cov_xy]
    u = np.array([math.cos(heading), math.sin(heading)])
    C = np.array([[c[0], c[1]], [c[2], c[3]]])
    var_s = max(float(u @ C @ u), (0.01 * route.spacing) ** 2)
    return Seed(s, var_s, dist, route.place_at(s))


# --- settings and the output --------------------------------------------------------------


@dataclass(frozen=True)
class TrackSettings:
    """The filter's settings (see ``[track]`` in config/lensd.toml)."""

    process_noise: float = 0.5  # acceleration std, places / s² (chosen by tools/fit_track_noise.py)
    measurement_noise: float = 0.0  # sigma of a right estimate, places; 0 = the fitted model's
    lost_after_s: float = 5.0
    gate_sigma: float = 3.0
    init_bins: int = 3
    max_speed: float = 4.0  # places / s

    @classmethod
    def from_config(cls, tc) -> "TrackSettings":
        names = {f for f in cls.__dataclass_fields__}
        return cls(**{k: getattr(tc, k) for k in names if hasattr(tc, k)})


@dataclass(frozen=True)
class Pose:
    """The track after one bin. ``s``/``v`` in ``units``; None where there is no position."""

    status: str
    t: float
    units: str
    s: float | None = None
    v: float | None = None
    cov_sv: tuple[float, float, float, float] | None = None  # (s, v) covariance, row-major
    place: float | None = None
    xy: tuple[float, float] | None = None
    heading: float | None = None
    heading_var: float | None = None  # rad²
    velocity_xy: tuple[float, float] | None = None
    cov_xy: tuple[float, float, float, float] | None = None
    since_fix_s: float | None = None
    # the bin's measurement: which place, whether used, why not
    measured_place: int | None = None
    reason: str = "no_estimate"
    mahalanobis: float | None = None
    measurement_sigma: float | None = None
    inlier_probability: float | None = None

    @property
    def var_s(self) -> float | None:
        return None if self.cov_sv is None else self.cov_sv[0]

    def body(self) -> dict[str, Any]:
        """The fields of a ``lensd.pose/1`` body (see :func:`lensd.bus.protocol.pose_body`);
        the optional along-route ones only where there is a track."""
        out = dict(
            status=self.status, position=self.xy, velocity=self.velocity_xy, covariance=self.cov_xy,
            place=self.place, units=self.units, since_fix_s=self.since_fix_s,
            measurement={
                "place": self.measured_place, "reason": self.reason,
                "mahalanobis": self.mahalanobis, "sigma": self.measurement_sigma,
                "inlier_probability": self.inlier_probability,
            },
        )
        for name, v in (("heading", self.heading), ("heading_var", self.heading_var), ("along", self.s),
                        ("along_velocity", self.v),
                        ("along_covariance", self.cov_sv)):
            if v is not None:
                out[name] = v
        return out


# --- filterpy, lazily -----------------------------------------------------------------------

KalmanFactory = Callable[[int, int], Any]


def filterpy_factory() -> KalmanFactory:
    """``filterpy.kalman.KalmanFilter``, or :class:`lensd.errors.MissingPackageError` saying
    how to install it (the ``track`` extra)."""
    try:
        from filterpy.kalman import KalmanFilter
    except ImportError:
        raise missing_package("the pose track", "filterpy", "track") from None
    return lambda dim_x, dim_z: KalmanFilter(dim_x=dim_x, dim_z=dim_z)


# --- the tracker ------------------------------------------------------------------------------


@dataclass
class _Candidate:
    t: float
    z: float  # route coordinate of the estimated place
    sigma: float  # of a right estimate, route units


class Tracker:
    """One route's pose track. Feed it every bin with :meth:`update`, in time order."""

    def __init__(self, route: Route, settings: TrackSettings = TrackSettings(), *,
                 kalman_factory: KalmanFactory | None = None, noise_model: NoiseModel = NOISE_MODEL):
        self.route = route
        self.settings = settings
        self.noise_model = noise_model
        self._factory = kalman_factory if kalman_factory is not None else filterpy_factory()
        self.quality = QualityNormaliser()
        self.reset()

    # -- state -------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the track (start, map swap, the robot was moved): ``initialising``."""
        self.status = "initialising"
        self.kf = None
        self._t: float | None = None  # time of the filter's state
        self._t_fix: float | None = None  # last accepted measurement
        self._run: list[_Candidate] = []
        self.quality.reset()
        self._pending_seed: Seed | None = None  # a seed for the route before a reset is dropped
        self.seeds = getattr(self, "seeds", 0)

    def request_seed(self, seed: Seed) -> None:
        """Start the track at ``seed`` on the next :meth:`update` (any thread may call it;
        a later request replaces one not yet applied)."""
        self._pending_seed = seed

    def seed(self, t: float, seed: Seed) -> None:
        """Start tracking at ``seed`` now (time ``t`` s): position ``seed.s`` with its
        variance, velocity 0 with the start's uncertainty (``max_speed``)."""
        kf = self._factory(2, 1)
        kf.x = np.array([[self.route.normalise(float(seed.s))], [0.0]])
        kf.P = np.diag([float(seed.var_s), (self.settings.max_speed * self.route.spacing) ** 2])
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[float(seed.var_s)]])
        self.kf = kf
        self._t = self._t_fix = float(t)
        self._run.clear()
        self.status = "tracking"
        self.seeds += 1

    def configure(self, settings: TrackSettings) -> None:
        """New noise settings (SIGHUP); the track goes on, the next step uses them."""
        self.settings = settings

    def _sigma_places(self) -> float:
        return self.settings.measurement_noise or self.noise_model.sigma

    def _q(self, dt: float) -> np.ndarray:
        a = self.settings.process_noise * self.route.spacing
        return a * a * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])

    def _predict(self, t: float) -> None:
        dt = max(t - self._t, 0.0)
        if dt > 0:
            self.kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            self.kf.Q = self._q(dt)
            self.kf.predict()
            self.kf.x[0, 0] = self.route.normalise(float(self.kf.x[0, 0]))
        self._t = t

    def _kalman_update(self, z: float, var: float, shared: float = 1.0) -> None:
        """One scalar measurement of position: ``z`` a (1, 1) column, ``H`` and ``R`` explicit.

        ``shared``: how many times the estimate's evidence is counted again by the ones
        around it (a sequence matcher's answers over L bins overlap in L-1 bins; the noise
        model's ``overlap`` exponent, fitted, says how much of that shows in the errors).
        The gain is the filter's own, from ``var``; the covariance is that of this gain
        applied to a noise of ``var x shared`` (the Joseph form with the inflated noise), so
        that evidence counted in L answers does not shrink the reported uncertainty L times."""
        s_pred = float(self.kf.x[0, 0])
        z_col = np.array([[s_pred + self.route.wrap(z - s_pred)]])  # the innovation wraps on a loop
        self.kf.update(z_col, R=np.array([[var]]), H=np.array([[1.0, 0.0]]))
        self.kf.x[0, 0] = self.route.normalise(float(self.kf.x[0, 0]))
        if shared > 1.0:
            K = np.asarray(self.kf.K, dtype=np.float64).reshape(2, 1)
            self.kf.P = self.kf.P + (shared - 1) * var * (K @ K.T)

    def _pda_update(self, z: float, var: float, pi: float, shared: float = 1.0) -> float:
        """The posterior of "right (prior ``pi``, Gaussian ``var``) or wrong (anywhere on
        the route)", moment-matched: the mean and covariance of that two-way mixture.
        Returns the probability that the estimate is right, given where it lies."""
        x0, P0 = self.kf.x.copy(), self.kf.P.copy()
        y = self.route.wrap(z - float(x0[0, 0]))
        S = float(P0[0, 0]) + var
        like = math.exp(-0.5 * y * y / S) / math.sqrt(2 * math.pi * S)
        u = 1.0 / max(self.route.length, self.route.spacing)  # a wrong estimate: anywhere
        beta = pi * like / (pi * like + (1 - pi) * u)
        self._kalman_update(z, var, shared)
        x1, P1 = self.kf.x.copy(), self.kf.P.copy()
        dx = x1 - x0
        dx[0, 0] = self.route.wrap(float(dx[0, 0]))
        self.kf.x = x0 + beta * dx
        self.kf.x[0, 0] = self.route.normalise(float(self.kf.x[0, 0]))
        self.kf.P = beta * P1 + (1 - beta) * P0 + beta * (1 - beta) * (dx @ dx.T)
        return beta

    def _mahalanobis(self, z: float, var: float) -> float:
        y = self.route.wrap(z - float(self.kf.x[0, 0]))
        return abs(y) / math.sqrt(float(self.kf.P[0, 0]) + var)

    # -- the step ------------------------------------------------------------------------------

    def update(self, t: float, place: int | None = None, *, score: float | None = None,
               margin: float | None = None, spikes: float = 0.0, bins: int = 1,
               top_k: Sequence[Sequence[float]] = ()) -> Pose:
        """One bin ending at ``t`` seconds: its place estimate (``place`` None: none) and
        the match quality (margin, the bin's output spikes, the bins in the sequence)."""
        st = self.settings
        seeded = self._pending_seed
        if seeded is not None:
            self._pending_seed = None
            self.seed(t, seeded)
        meas = None
        if place is not None and margin is not None and 0 <= int(place) < self.route.n_places:
            mr, sr = self.quality.ratios(float(margin), float(spikes))
            pi = max(self.noise_model.inlier_probability(mr, sr, int(bins)), PI_FLOOR)
            meas = (int(place), pi)
        if self.status == "tracking":
            self._predict(t)
            if meas is None:
                return self._finish(t, None, "seeded" if seeded is not None else "no_estimate")
            p, pi = meas
            cands = [p] + [int(c[0]) for c in top_k if int(c[0]) != p and 0 <= int(c[0]) < self.route.n_places]
            best = None  # the gate asks "is this where a right estimate would be?": the inlier sigma
            for c in cands:
                d = self._mahalanobis(self.route.s[c], self._var(c, 1.0))
                if d <= st.gate_sigma and (best is None or d < best[1]):
                    best = (c, d)
                if best is not None and best[0] == p:
                    break  # the best match passes: use it
            if best is None:
                d0 = self._mahalanobis(self.route.s[p], self._var(p, 1.0))
                return self._finish(t, p, "gated", d0, math.sqrt(self._var(p)), pi)
            c, d = best
            pi_c = pi if c == p else PI_FLOOR  # a runner-up: as doubtful as an estimate can be
            var = self._var(c, 1.0)
            beta = self._pda_update(float(self.route.s[c]), var, pi_c, shared=max(int(bins), 1) ** self.noise_model.overlap)
            self._t_fix = t
            return self._finish(t, c, "accepted", d, math.sqrt(var), beta)
        # initialising or lost: collect a consistent run
        if meas is None:
            if self._run and t - self._run[-1].t > st.lost_after_s:
                self._run.clear()
            return self._finish(t, None, "no_estimate")
        p, pi = meas
        sig = self._sigma_places() * self.route.local_spacing(p)
        self._run.append(_Candidate(t, float(self.route.s[p]), sig))
        self._run = self._run[-max(st.init_bins, 1):]
        if len(self._run) >= st.init_bins and self._try_init():
            self._run.clear()
            return self._finish(t, p, "initialised", None, sig, pi)
        return self._finish(t, p, "collecting", None, sig, pi)

    def _var(self, place: int, pi: float = 1.0) -> float:
        sig = self._sigma_places() * self.route.local_spacing(place)
        return sig * sig / pi

    def _try_init(self) -> bool:
        """Start the filter from a weighted line through the run, if it is one."""
        st = self.settings
        run = self._run
        t_end = run[-1].t
        z = [run[0].z]
        for c in run[1:]:  # unwrap along a loop
            z.append(z[-1] + self.route.wrap(c.z - z[-1]))
        z = np.array(z)
        tt = np.array([c.t - t_end for c in run])
        w = np.array([1.0 / (c.sigma * c.sigma) for c in run])
        if len(run) == 1:
            x, cov = np.array([z[0], 0.0]), np.diag([1.0 / w[0], (st.max_speed * self.route.spacing) ** 2])
        else:
            A = np.column_stack([np.ones_like(tt), tt])
            info = A.T @ (A * w[:, None])
            if abs(np.linalg.det(info)) < 1e-12:
                return False
            cov = np.linalg.inv(info)
            x = cov @ (A.T @ (w * z))
            resid = z - A @ x
            if np.any(np.abs(resid) * np.sqrt(w) > st.gate_sigma):
                return False
        if abs(x[1]) > st.max_speed * self.route.spacing:
            return False
        kf = self._factory(2, 1)
        kf.x = np.array([[self.route.normalise(float(x[0]))], [float(x[1])]])
        kf.P = np.array(cov, dtype=np.float64)
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[float(1.0 / w[-1])]])
        self.kf = kf
        self._t = self._t_fix = t_end
        self.status = "tracking"
        return True

    def _finish(self, t: float, measured: int | None, reason: str, maha: float | None = None,
                sigma: float | None = None, pi: float | None = None) -> Pose:
        st = self.settings
        if self.status == "tracking" and self._t_fix is not None and t - self._t_fix > st.lost_after_s:
            self.status = "lost"
            self.kf = None
            self._run.clear()
        since = None if self._t_fix is None else max(t - self._t_fix, 0.0)
        common = dict(t=t, units=self.route.units, since_fix_s=since, measured_place=measured, reason=reason,
                      mahalanobis=maha, measurement_sigma=sigma, inlier_probability=pi)
        if self.status != "tracking":
            return Pose(status=self.status, **common)
        s, v = float(self.kf.x[0, 0]), float(self.kf.x[1, 0])
        P = np.asarray(self.kf.P, dtype=np.float64)
        pose = Pose(status="tracking", s=s, v=v, cov_sv=(float(P[0, 0]), float(P[0, 1]), float(P[1, 0]), float(P[1, 1])),
                    place=self.route.place_at(s), **common)
        at = self.route.pose_at(s)
        if at is None:
            return pose
        x, y, th = at
        c, sn = math.cos(th), math.sin(th)
        # across the route the place estimate says nothing: a position anywhere within one
        # place spacing of the polyline (uniform, variance spacing²/12)
        var_cross = self.route.spacing ** 2 / 12.0
        rot = np.array([[c, -sn], [sn, c]])
        cxy = rot @ np.diag([P[0, 0], var_cross]) @ rot.T
        heading = th if v >= 0 else math.atan2(-sn, -c)
        return replace(pose, xy=(x, y), heading=heading, heading_var=self.route.heading_variance(s, float(P[0, 0])),
                       velocity_xy=(v * c, v * sn),
                       cov_xy=(float(cxy[0, 0]), float(cxy[0, 1]), float(cxy[1, 0]), float(cxy[1, 1])))


# --- a whole sequence (lensd eval --track) ---------------------------------------------------


@dataclass
class TrackRun:
    """The track over a query sequence: one :class:`Pose` per query."""

    poses: list[Pose] = field(default_factory=list)

    @property
    def tracking(self) -> np.ndarray:
        return np.array([p.status == "tracking" for p in self.poses], dtype=bool)

    @property
    def places(self) -> np.ndarray:
        """Fractional place per query, NaN where the track has no position."""
        return np.array([np.nan if p.place is None else p.place for p in self.poses])

    @property
    def coords(self) -> np.ndarray:
        return np.array([np.nan if p.s is None else p.s for p in self.poses])

    @property
    def sigmas(self) -> np.ndarray:
        return np.array([np.nan if p.var_s is None else math.sqrt(max(p.var_s, 0.0)) for p in self.poses])


def run_sequence(route: Route, matches: Sequence[Any], spikes: Sequence[float], *, bin_s: float = 1.0,
                 settings: TrackSettings = TrackSettings(), kalman_factory: KalmanFactory | None = None,
                 noise_model: NoiseModel = NOISE_MODEL, min_spikes: int = 1) -> TrackRun:
    """Run the tracker over per-bin matches (objects with place, score, margin, top_k,
    bins — :class:`lensd.core.matching.Match`) as the daemon would: a bin with fewer than
    ``min_spikes`` output spikes has no estimate."""
    tr = Tracker(route, settings, kalman_factory=kalman_factory, noise_model=noise_model)
    out = TrackRun()
    for i, (m, n) in enumerate(zip(matches, spikes)):
        t = (i + 1) * bin_s
        if m is None or n < min_spikes or m.warming_up:  # as the daemon: no estimate while warming up
            out.poses.append(tr.update(t, None, spikes=n))
        else:
            out.poses.append(tr.update(t, m.place, score=m.score, margin=m.margin, spikes=n, bins=m.bins,
                                       top_k=m.top_k))
    return out
