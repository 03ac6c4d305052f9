"""Teach and repeat: a map from one drive's events, a drive's ground truth, a map extended.

The numerical core of ``lensd train --events``, ``lensd eval --events``, ``lensd map extend``
and the daemon's ``map/teach``: events in (an array, or a recording read in bounded
chunks), maps and arrays out; no bus, no device. Every drive goes through the map's own
front end exactly as the software Speck does (:func:`lensd.teach.route.front_end_events`), places
are time or distance bins (:mod:`lensd.teach.route`), maps are made by
:func:`lensd.maps.pipeline.make_map` / extended by :func:`lensd.maps.pipeline.extend_map`, calibrated
on the drive's own 1 s bins through the chip's event path, and fit-checked for Speck2f.
"""
from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from lensd.core import chip as chipmod
from lensd.core.events import EVENT_DTYPE
from lensd.core.frontend import FrontEnd
from lensd.core.matching import DEFAULT_SEQUENCE_LENGTH
from lensd.core.network import TrainConfig
from lensd.errors import DataError
from lensd.io.mapfile import Place, PlaceMap, Preprocessing
from lensd.maps import pipeline
from lensd.teach import route

CHUNK_EVENTS = 1 << 20
MAX_RECORDINGS = 32


class TeachError(DataError):
    """A drive that cannot make (or extend) a map: too short, no events, does not fit."""


def chunks_of(source, chunk_events: int = CHUNK_EVENTS) -> Iterator[np.ndarray]:
    """Events in bounded chunks from an EVENT_DTYPE array or an event file."""
    if isinstance(source, np.ndarray):
        if source.dtype != EVENT_DTYPE:
            raise TeachError(f"expected EVENT_DTYPE events, got {source.dtype}")
        for i in range(0, len(source), chunk_events):
            yield source[i : i + chunk_events]
        return
    from lensd.io.recording import iter_event_chunks

    yield from iter_event_chunks(source, chunk_events)


@dataclass(frozen=True)
class Drive:
    """One drive through a front end: its input events and its time span (device µs).
    ``t0`` is the first event's whole second: the device's bins of this drive start there."""

    t: np.ndarray
    idx: np.ndarray
    t_first: int
    t_last: int
    n_inputs: int
    bin_us: int

    @property
    def t0(self) -> int:
        return (self.t_first // 1_000_000) * 1_000_000

    @property
    def n_bins(self) -> int:
        """The device's bins of this drive (the last one may be partly covered)."""
        return (self.t_last - self.t0) // self.bin_us + 1

    def bin_counts(self) -> np.ndarray:
        """(bins, inputs) counts of the device's fixed bins, what the daemon sees."""
        b = (self.t - self.t0) // self.bin_us
        flat = b * self.n_inputs + self.idx
        return np.bincount(flat, minlength=self.n_bins * self.n_inputs).reshape(self.n_bins, self.n_inputs).astype(np.float64)

    def bin_places(self, bins: route.PlaceBins) -> np.ndarray:
        """For each device bin, the place of ``bins`` its centre lies in (-1: none)."""
        centres = self.t0 + self.bin_us * (np.arange(self.n_bins) + 0.5)
        k = np.searchsorted(bins.edges, centres, side="right") - 1
        return np.where((k >= 0) & (k < bins.n), k, -1)

    def chip_responses(self, m: PlaceMap) -> np.ndarray:
        """The chip's place counts per device bin, on the software Speck (event path)."""
        return chipmod.run_events(m.chip, self.t - self.t0, self.idx, self.n_bins, self.bin_us).astype(np.float64)


def read_drive(source, pre: Preprocessing) -> Drive:
    """A drive's events through the front end ``pre`` describes (hot-pixel tracking as on
    the device), in bounded memory for a file."""
    fe = FrontEnd.from_preprocessing(pre)
    try:
        t, idx, first, last = route.front_end_events(chunks_of(source), fe)
    except DataError as e:
        raise TeachError(str(e)) from None
    return Drive(t, idx, first, last, fe.n_inputs, pre.bin_us)


def resolve_hot_pixels(source, pre: Preprocessing, hot_pixel_hz) -> Preprocessing:
    """``pre`` with its hot-pixel limit: a number, None/"off", or "auto" (from the drive,
    :func:`lensd.teach.route.auto_hot_pixel_hz`)."""
    if hot_pixel_hz in (None, "off"):
        return replace(pre, hot_pixel_hz=None)
    if hot_pixel_hz == "auto":
        return replace(pre, hot_pixel_hz=route.auto_hot_pixel_hz(chunks_of(source), tuple(pre.sensor_size)))
    hz = float(hot_pixel_hz)
    if not (hz > 0 and math.isfinite(hz)):
        raise TeachError(f"hot-pixel limit must be > 0 Hz, 'auto' or 'off', got {hot_pixel_hz!r}")
    return replace(pre, hot_pixel_hz=hz)


def drive_places(drive: Drive, track: route.Track | None, every_s: float | None = None,
                 every_m: float | None = None) -> route.PlaceBins:
    """The drive's places: every ``every_m`` metres of travel (needs a track), else every
    ``every_s`` seconds (default 1 s, the device's bin)."""
    if every_m is not None and track is None:
        raise TeachError("places every N metres need positions (--positions CSV)")
    lo, hi = drive.t_first, drive.t_last + 1
    if track is not None:  # places only where both events and positions are
        if drive.t_last < track.t[0] or drive.t_first > track.t[-1]:
            raise TeachError(
                f"the positions ({track.t[0] / 1e6:.1f}..{track.t[-1] / 1e6:.1f} s) do not overlap the events "
                f"({drive.t_first / 1e6:.1f}..{drive.t_last / 1e6:.1f} s): are both on the device's clock?")
        lo, hi = max(lo, int(track.t[0])), min(hi, int(track.t[-1]) + 1)
    if every_m is not None:
        return route.distance_places(track, every_m, lo, hi)
    return route.time_places(lo, hi, 1.0 if every_s is None else every_s, track, align_us=1_000_000)


def _places(bins: route.PlaceBins, start: int, prefix: str) -> list[Place]:
    pos = bins.positions
    return [Place(start + k, f"{prefix}-{start + k:04d}", None if pos is None else (float(pos[k, 0]), float(pos[k, 1])))
            for k in range(bins.n)]


def _origin_note(track: route.Track | None) -> dict:
    return {} if track is None or track.origin is None else {"positions_origin": list(track.origin)}


@dataclass
class Taught:
    """The front half of a build: one drive through its front end, cut into places, and each
    place's input counts (what :func:`build_map` and :func:`build_route` train on)."""

    pre: Preprocessing
    drive: Drive
    bins: route.PlaceBins
    counts: np.ndarray
    track: route.Track | None


def read_taught(source, *, pre: Preprocessing = Preprocessing(), track: route.Track | None = None,
                every_s: float | None = None, every_m: float | None = None, hot_pixel_hz="auto",
                sequence_length: int = DEFAULT_SEQUENCE_LENGTH, min_places: int | None = None) -> Taught:
    """A drive's events through the front end (hot-pixel limit resolved), its places and
    their counts; TeachError when it is too short or nothing reaches the network."""
    pre = resolve_hot_pixels(source, pre, hot_pixel_hz)
    drive = read_drive(source, pre)
    bins = drive_places(drive, track, every_s, every_m)
    need = max(2, int(sequence_length) if min_places is None else int(min_places))
    if bins.n < need:
        what = f"{bins.spacing:g} m" if bins.kind == "distance" else f"{bins.spacing:g} s"
        raise TeachError(f"the drive is too short: {bins.n} places (one every {what}), need at least {need}")
    counts = route.place_counts(drive.t, drive.idx, drive.n_inputs, bins, pre.bin_us)
    if not counts.any():
        raise TeachError("no events reach the network input (wrong sensor size, ROI, or everything muted as hot?)")
    return Taught(pre, drive, bins, counts, track)


def _train_places(tau: Taught, a: int, b: int, places: list[Place], *, features, cfg: TrainConfig,
                  sequence_length: int, source_note: str, model: str, source, progress=None,
                  whole: bool = False) -> PlaceMap:
    """A map of places ``a..b-1`` of the drive: trained, fit-checked (TeachError), calibrated
    on the drive's own events of those places through the chip's event path, with where its
    places came from. ``whole``: the map of the whole drive, calibrated on all its bins."""
    pre, drive, bins = tau.pre, tau.drive, tau.bins
    n = b - a
    if model == "stdp":
        if features == "auto":
            try:
                features = chipmod.max_features(drive.n_inputs, n, pre)
            except ValueError:
                most = pipeline.max_places(drive.n_inputs, 1, pre)
                raise TeachError(f"{n} places do not fit on Speck2f with any feature layer: at most {most} places "
                                 "fit; use a larger place spacing or a shorter drive") from None
        cfg = replace(cfg, features=int(features))
    m = pipeline.make_map(tau.counts[a:b], cfg, preprocessing=pre, places=places,
                          sequence_length=sequence_length, source=source_note, progress=progress, model=model)
    fit = chipmod.check_chip_fit(m.chip, pre)
    if not fit.fits:
        raise TeachError(f"a {'-'.join(map(str, m.shape))} map of {'this drive' if whole else f'{n} places'} does "
                         "not fit on Speck2f: " + "; ".join(fit.problems))
    if whole:
        pipeline.calibrate_events(m, drive.t - drive.t0, drive.idx, drive.n_bins, drive.bin_us)
    else:  # its own stretch: the events of its places, the first device bin its first place's
        lo, hi = int(bins.edges[a]), int(bins.edges[b])
        t_first = drive.t0 + ((lo - drive.t0) // drive.bin_us) * drive.bin_us
        sel = (drive.t >= lo) & (drive.t < hi)
        n_bins = max(1, -(-(hi - t_first) // drive.bin_us))
        pipeline.calibrate_events(m, drive.t[sel] - t_first, drive.idx[sel], n_bins, drive.bin_us)
    m.training.update({"places_from": {"kind": bins.kind, "spacing": bins.spacing}, **_origin_note(tau.track),
                       **_recordings([], source)})
    return m


def build_map(source, *, pre: Preprocessing = Preprocessing(), track: route.Track | None = None,
              every_s: float | None = None, every_m: float | None = None, hot_pixel_hz="auto",
              features="auto", cfg: TrainConfig = TrainConfig(), sequence_length: int = DEFAULT_SEQUENCE_LENGTH,
              min_places: int | None = None, name: str = "place", source_note: str = "lensd teach",
              model: str = "stdp", progress: Callable | None = None) -> tuple[PlaceMap, dict]:
    """Train a map on one drive. Returns the map (fit-checked; TeachError if it would not
    fit or the drive is too short) and a report dict (places, spacing, events, seconds)."""
    tau = read_taught(source, pre=pre, track=track, every_s=every_s, every_m=every_m, hot_pixel_hz=hot_pixel_hz,
                      sequence_length=sequence_length, min_places=min_places)
    m = _train_places(tau, 0, tau.bins.n, _places(tau.bins, 0, name), features=features, cfg=cfg,
                      sequence_length=sequence_length, source_note=source_note, model=model, source=source,
                      progress=progress, whole=True)
    return m, _report(tau.drive, tau.bins, m)


#: the STDP kind's feature layer an atlas's segment size is set by when ``features="auto"``
#: (the paper's 63; each segment then gets as many features as fit its own places)
ATLAS_STDP_FEATURES = 63


def _probe(tau: Taught, model: str) -> PlaceMap:
    """A map of the drive's first places, to read the kind's layers off (their sizes do not
    depend on the places)."""
    return pipeline.make_map(tau.counts[: min(len(tau.counts), 4)], preprocessing=tau.pre, model=model)


def segment_capacity(tau: Taught, model: str, features="auto") -> int:
    """The most places one segment map of this drive can hold on Speck2f: the STDP kind with
    its feature count (``auto``: :data:`ATLAS_STDP_FEATURES`), the template kind with its
    fixed feature chain."""
    n_in = tau.drive.n_inputs
    if model == "stdp":
        f = ATLAS_STDP_FEATURES if features == "auto" else int(features)
        return pipeline.max_places(n_in, f, tau.pre)
    probe = _probe(tau, model)
    return pipeline.max_places(0, 0, fits=lambda p: pipeline.place_fit(probe, p).fits)


def whole_fits(tau: Taught, model: str, features="auto") -> bool:
    """Whether one map of all the drive's places fits one Speck2f (what :func:`build_map`
    makes: the STDP kind's automatic feature count shrinks its feature layer to fit)."""
    n = tau.bins.n
    if model == "stdp":
        return chipmod.check_network_fit(tau.drive.n_inputs, 1 if features == "auto" else int(features), n,
                                         tau.pre).fits
    return pipeline.place_fit(_probe(tau, model), n).fits


def _auto_segments(n_places: int, capacity: int, overlap: int | None, sequence_length: int,
                   hint: str = "") -> tuple[int, int | None]:
    """Segments as large as fit (``capacity`` places) for ``n_places`` that do not fit one
    chip, and the overlap (default 2 L + 2, at most a segment less one); TeachError when a
    segment cannot hold two sequence windows."""
    from lensd.maps.atlas import default_overlap

    if capacity <= 2 * int(sequence_length):
        raise TeachError(f"{n_places} places do not fit on Speck2f, and a segment holds at most {capacity}: "
                         f"too few for an atlas{hint}")
    if overlap is None:
        overlap = min(default_overlap(sequence_length), capacity - 1)
    return capacity, overlap


def _atlas_overlap(segment_places: int, overlap: int | None, sequence_length: int) -> int:
    from lensd.maps.atlas import default_overlap

    ov = default_overlap(sequence_length) if overlap is None else int(overlap)
    if ov < 2 * int(sequence_length):
        raise TeachError(f"an atlas overlap of {ov} places is less than two sequence windows "
                         f"({2 * int(sequence_length)}): no full window on both sides of a seam")
    if segment_places <= ov:
        raise TeachError(f"segments of {segment_places} places cannot overlap by {ov} (two sequence windows and a "
                         "margin): give more places per segment or a smaller overlap")
    return ov


def build_route(source, *, pre: Preprocessing = Preprocessing(), track: route.Track | None = None,
                every_s: float | None = None, every_m: float | None = None, hot_pixel_hz="auto",
                features="auto", cfg: TrainConfig = TrainConfig(), sequence_length: int = DEFAULT_SEQUENCE_LENGTH,
                min_places: int | None = None, name: str = "place", source_note: str = "lensd teach",
                model: str = "stdp", progress: Callable | None = None, segment_places: int | None = None,
                overlap: int | None = None):
    """One drive as a map, or as an atlas (:class:`lensd.io.atlas.Atlas`) of segment maps.

    An atlas when ``segment_places`` is given (segments of at most that many places,
    consecutive ones sharing ``overlap``, default 2 L + 2), or by itself when the drive's
    places do not fit one chip (:func:`whole_fits`): segments as large as fit
    (:func:`segment_capacity`). Every segment is trained on its own places (names and
    positions kept, numbered from 0 in the segment; :func:`lensd.maps.atlas.build_atlas`),
    fit-checked and calibrated on its own stretch of the drive's events, its first device
    bin its first place's. Returns ``(map or atlas, report)``; the report of an atlas says
    ``segments``, ``segment_places`` and ``overlap``."""
    from lensd.maps import atlas as core_atlas

    tau = read_taught(source, pre=pre, track=track, every_s=every_s, every_m=every_m, hot_pixel_hz=hot_pixel_hz,
                      sequence_length=sequence_length, min_places=min_places)
    kw = dict(features=features, cfg=cfg, sequence_length=sequence_length, source_note=source_note, model=model,
              source=source)
    if segment_places is None:
        if whole_fits(tau, model, features):
            m = _train_places(tau, 0, tau.bins.n, _places(tau.bins, 0, name), progress=progress, whole=True, **kw)
            return m, _report(tau.drive, tau.bins, m)
        segment_places, overlap = _auto_segments(tau.bins.n, segment_capacity(tau, model, features), overlap,
                                                 sequence_length, "; use a larger place spacing")
    ov = _atlas_overlap(int(segment_places), overlap, sequence_length)
    rows = np.arange(tau.bins.n)[:, None]  # build_atlas hands each segment its rows: here, their indices

    def make(r, places):
        a, b = int(r[0, 0]), int(r[-1, 0]) + 1
        return _train_places(tau, a, b, places, **kw)

    at = core_atlas.build_atlas(rows, make, segment_places=int(segment_places), overlap=ov,
                                places=_places(tau.bins, 0, name), source=source_note,
                                progress=(lambda i, n: progress(i, n, "segments")) if progress else None)
    rep = _report(tau.drive, tau.bins, at.segments[0].map)
    rep.update(segments=len(at.segments), segment_places=int(segment_places), overlap=ov)
    return at, rep


def file_sha256(path: str | Path) -> str:
    """The hex SHA-256 of a file's content (read in 1 MiB pieces)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def recording_entry(source) -> dict[str, str]:
    """How a map names a recording it was made from: the file's name and its content hash,
    never its path (a path of the teaching machine would travel in every shared map)."""
    if isinstance(source, np.ndarray):
        return {"name": "<array>", "sha256": hashlib.sha256(np.ascontiguousarray(source).tobytes()).hexdigest()}
    return {"name": Path(source).name, "sha256": file_sha256(source)}


def _recordings(before: list, source) -> dict:
    """The recordings a map was made from (for an exact recalibration when extending); past
    :data:`MAX_RECORDINGS` the list is dropped (the map's description must fit a message).
    Entries of older maps (absolute paths) are carried over as their file names."""
    old = [r if isinstance(r, dict) else {"name": Path(str(r)).name} for r in before]
    rec = old + [recording_entry(source)]
    return {"recordings": rec if len(rec) <= MAX_RECORDINGS else []}


def recording_names(m: PlaceMap) -> list[str]:
    """The file names of the recordings ``m`` says it was made from."""
    rec = m.training.get("recordings")
    if not isinstance(rec, list):
        return []
    return [str(r.get("name")) if isinstance(r, dict) else Path(str(r)).name for r in rec]


def earlier_recordings(m: PlaceMap, near: Iterable[str | Path] = ()) -> list[str] | None:
    """The recordings ``m`` was made from, found by name in the directories ``near`` and
    checked by content hash, if every one is there (else None). An older map's absolute
    path counts when that file still exists."""
    rec = m.training.get("recordings")
    if not isinstance(rec, list) or not rec:
        return None
    dirs = [Path(d) for d in near]
    found: list[str] = []
    for r in rec:
        if isinstance(r, str):  # an older map: an absolute path
            if not Path(r).is_file():
                return None
            found.append(r)
            continue
        if not isinstance(r, dict) or not isinstance(r.get("name"), str) or not isinstance(r.get("sha256"), str):
            return None
        name = Path(r["name"]).name  # a name, never a path (a map may come from anybody)
        hit = next((str(d / name) for d in dirs if name not in ("", ".", "..") and (d / name).is_file()
                    and file_sha256(d / name) == r["sha256"]), None)
        if hit is None:
            return None
        found.append(hit)
    return found


def _report(drive: Drive, bins: route.PlaceBins, m: PlaceMap) -> dict:
    return {"places": bins.n, "place_kind": bins.kind, "spacing": bins.spacing, "input_events": int(len(drive.t)),
            "seconds": round((drive.t_last - drive.t_first) / 1e6, 3), "shape": list(m.shape),
            "hot_pixel_hz": m.preprocessing.hot_pixel_hz}


def map_origin(m: PlaceMap) -> tuple[float, float] | None:
    o = m.training.get("positions_origin")
    return (float(o[0]), float(o[1])) if isinstance(o, list) and len(o) == 2 else None


EXPERIENCE_MODES = ("auto", "off")
#: a bin whose matcher margin reaches this fraction of the map's own median margin (its
#: earlier drives through its own matcher) is taken as a revisit when there are no positions
REVISIT_MARGIN_FRACTION = 0.5
#: ... and when at least this fraction of the place bin's device bins agree on the place (±1)
REVISIT_AGREEMENT = 0.5


def revisits_by_position(m: PlaceMap, bins: route.PlaceBins, radius_m: float | None = None) -> tuple[np.ndarray, float] | None:
    """For each new place bin, the mapped place within ``radius_m`` of its position (the
    nearest; -1: none), and the radius used (default: the map's median place spacing). None
    when the bins or the map's places have no positions."""
    from lensd.core import experiences

    places = experiences.place_list(m)
    if bins.positions is None or any(p.position is None for p in places) or not places:
        return None
    pxy = np.array([p.position for p in places], dtype=np.float64)
    if radius_m is None:
        gaps = np.hypot(*np.diff(pxy, axis=0).T) if len(pxy) > 1 else np.array([1.0])
        radius_m = float(np.median(gaps[gaps > 0])) if (gaps > 0).any() else 1.0
    d = np.hypot(bins.positions[:, None, 0] - pxy[None, :, 0], bins.positions[:, None, 1] - pxy[None, :, 1])
    near = d.argmin(axis=1)
    return np.where(d[np.arange(len(near)), near] <= radius_m, near, -1), float(radius_m)


def _drive_matches(m: PlaceMap, drive: Drive) -> list:
    from lensd.core import matching

    resp = drive.chip_responses(m)
    single = pipeline.scores(m, resp, "chip")
    mt = matching.matcher_for_map(m)
    return pipeline.online_matches(single, mt.length, matcher=mt, activity=resp.sum(axis=1))


def revisit_margin(m: PlaceMap, old_drives: list[Drive]) -> float | None:
    """The margin a revisit must reach: :data:`REVISIT_MARGIN_FRACTION` of the median margin
    of the map's own matcher on the drives it was made from (its own statistics); None
    without them."""
    if not old_drives:
        return None
    margins = [mt.margin for d in old_drives for mt in _drive_matches(m, d) if mt is not None and not mt.warming_up]
    margins = [x for x in margins if x is not None and np.isfinite(x)]
    return REVISIT_MARGIN_FRACTION * float(np.median(margins)) if margins else None


def revisits_by_localisation(m: PlaceMap, drive: Drive, bins: route.PlaceBins, threshold: float) -> np.ndarray:
    """For each new place bin, the mapped place the map's own matcher localises it at (-1:
    none): at least :data:`REVISIT_AGREEMENT` of its device bins estimate that place (±1)
    with a margin of at least ``threshold``, and a neighbouring place bin revisits a place
    within 3 of it (an isolated one is taken for an alias)."""
    matches = _drive_matches(m, drive)
    where = drive.bin_places(bins)
    out = np.full(bins.n, -1, dtype=np.int64)
    for k in range(bins.n):
        est = [mt for mt, b in zip(matches, where) if b == k]
        good = [int(mt.place) for mt in est if mt is not None and not mt.warming_up and mt.margin is not None
                and mt.margin >= threshold]
        if not est or not good:
            continue
        vals, cnt = np.unique(good, return_counts=True)
        p = int(vals[cnt.argmax()])
        agree = sum(abs(g - p) <= 1 for g in good)
        if agree >= REVISIT_AGREEMENT * len(est):
            out[k] = p
    # a revisit is part of a run: one whose neighbouring place bins are no revisit of a place
    # near it is an alias (a look-alike elsewhere on the route), not a revisit
    keep = out.copy()
    for k in range(bins.n):
        if out[k] < 0:
            continue
        near = [out[j] for j in (k - 1, k + 1) if 0 <= j < bins.n and out[j] >= 0 and abs(out[j] - out[k]) <= 3]
        if not near:
            keep[k] = -1
    return keep


def extend(m: PlaceMap, source, *, track: route.Track | None = None, every_s: float | None = None,
           every_m: float | None = None, name: str = "place", min_places: int = 1, earlier="auto",
           progress: Callable | None = None, experiences: str = "auto",
           revisit_m: float | None = None, segment_places: int | None = None, overlap: int | None = None,
           atlas_when_full: bool = False):
    """``m`` with a new drive added (see :func:`lensd.maps.pipeline.extend_map`): bins that
    revisit mapped places become further *experiences* of those places (new output neurons
    standing for existing place ids, :mod:`lensd.core.experiences`), bins beyond the mapped
    route new places. A revisit is decided by position where the drive and the map have
    positions (within ``revisit_m``, default the map's place spacing), else by localising the
    drive with the map's own matcher, its margin measured against the map's own margins on
    the drives it was made from (:func:`revisit_margin`); with neither, every bin is a new
    place and the report says so (``experiences_note``). ``experiences="off"``: every bin a
    new place, as before.

    The place spacing defaults to the map's own (``places_from``); the drive goes through
    the map's front end, hot-pixel limit included. ``earlier``: the drives ``m`` was made
    from (a list of sources), ``"auto"`` (its recorded recordings, when all are still on
    disk) or None: with them every place is recalibrated exactly on all drives; without,
    the new places' statistics over the earlier drives are estimated.

    An atlas instead of a map (:func:`cut_atlas`; the report says ``segments``) with
    ``segment_places``, or with ``atlas_when_full`` when the extended map does not fit one
    chip (else TeachError saying how many places fit). The design: the map is extended on
    the host as one map without the fit check, then cut into segments by slicing its place
    layer. A map with experiences (several neurons for a place), or a drive that adds
    some, is refused for an atlas: a segment is a run of places of one neuron each."""
    from lensd.core import experiences as exps

    if experiences not in EXPERIENCE_MODES:
        raise TeachError(f"experiences must be one of {', '.join(EXPERIENCE_MODES)}, got {experiences!r}")
    how = m.training.get("places_from") or {}
    if every_s is None and every_m is None:
        if how.get("kind") == "distance" and track is not None:
            every_m = float(how["spacing"])
        else:
            every_s = float(how.get("spacing", 1.0)) if how.get("kind") == "time" else 1.0
    drive = read_drive(source, m.preprocessing)
    bins = drive_places(drive, track, every_s, every_m)
    if bins.n < max(1, min_places):
        raise TeachError(f"the new drive is too short: {bins.n} places, need at least {max(1, min_places)}")
    counts = route.place_counts(drive.t, drive.idx, drive.n_inputs, bins, m.preprocessing.bin_us)
    if earlier == "auto":  # beside the new drive (a teach directory), or here
        near = ([Path(source).parent] if not isinstance(source, np.ndarray) else []) + [Path.cwd()]
        earlier = earlier_recordings(m, near)
    old_drives = [read_drive(src, m.preprocessing) for src in earlier] if earlier else None

    rev = np.full(bins.n, -1, dtype=np.int64)
    decided, note = "off", None
    if experiences == "auto":
        by_pos = revisits_by_position(m, bins, revisit_m)
        if by_pos is not None:
            rev, radius = by_pos
            decided = f"positions (within {radius:.2f} m of a mapped place)"
        else:
            thr = revisit_margin(m, old_drives or [])
            if thr is not None:
                rev = revisits_by_localisation(m, drive, bins, thr)
                decided = f"localisation (margin >= {thr:.3g}, half the map's own median)"
            else:
                decided = "none"
                note = ("no positions and no earlier drives to set a localisation threshold: every bin is a new "
                        "place; if this drive repeats the mapped route, give its positions (or the map's drives) "
                        "so that it adds experiences instead of doubling the map")

    n_old_neurons = m.shape[2]
    n_old_places = exps.n_places(m)
    old_of = exps.experience_of(m)
    old_of = np.arange(n_old_neurons) if old_of is None else old_of
    pos = bins.positions
    roots = exps.place_list(m)
    places: list[Place] = []
    of = list(int(v) for v in old_of)
    nxt = n_old_places
    for k in range(bins.n):
        xy = None if pos is None else (float(pos[k, 0]), float(pos[k, 1]))
        if rev[k] >= 0:
            pid = int(rev[k])
            places.append(Place(n_old_neurons + k, roots[pid].name, xy if xy is not None else roots[pid].position))
        else:
            pid = nxt
            nxt += 1
            places.append(Place(n_old_neurons + k, f"{name}-{pid:04d}", xy))
        of.append(pid)

    def earlier_responses(new: PlaceMap) -> dict:
        return {"chip": np.vstack([d.chip_responses(new) for d in old_drives]),
                "float": np.vstack([pipeline.responses(new, d.bin_counts(), "float") for d in old_drives])}

    total = n_old_neurons + bins.n  # one neuron per bin: a new place or an experience
    want_atlas = segment_places is not None or (atlas_when_full and not pipeline.place_fit(m, total).fits)
    if want_atlas and (any(of[i] != i for i in range(len(of)))):
        n_exp = int((rev >= 0).sum())
        raise TeachError(
            f"the extended map cannot be cut into atlas segments: its {nxt} places have {total} neurons "
            f"({'the map has experiences' if n_old_neurons != n_old_places else f'{n_exp} bins of the drive revisit mapped places'}), "
            "and an atlas segment is a run of places of one neuron each; extend with --experiences off, or train "
            "the route anew as an atlas (lensd train --events ... --segment-places N)")
    seen: list = []  # (map, its chip responses on the new drive): the atlas cut below needs them again

    def chip_on_drive(new: PlaceMap) -> np.ndarray:
        if not seen or seen[0][0] is not new:
            seen[:] = [(new, drive.chip_responses(new))]
        return seen[0][1]

    try:
        out = pipeline.extend_map(m, counts, places=places,
                                  calibration=lambda new: (chip_on_drive(new), drive.bin_places(bins)),
                                  earlier=earlier_responses if old_drives else None, progress=progress,
                                  check_fit=not want_atlas)
    except pipeline.ExtendError as e:
        raise TeachError(str(e)) from None
    n_exp = int((rev >= 0).sum())
    if any(of[i] != i for i in range(len(of))):
        out.matching[exps.KEY] = of
    else:
        out.matching.pop(exps.KEY, None)
    out.training["experiences_added"] = {"experiences": n_exp, "new_places": int(bins.n - n_exp), "by": decided}
    prev = m.training.get("recordings") if isinstance(m.training.get("recordings"), list) else []
    out.training.update(_recordings(prev, source))
    rep = _report(drive, bins, out)
    rep["recalibrated_on"] = "all drives" if old_drives else "the new drive (earlier drives estimated)"
    rep.update(experiences=n_exp, new_places=int(bins.n - n_exp), experiences_by=decided,
               experiences_note=note, **{"map_" + k: v for k, v in exps.summary(out).items()})
    if not want_atlas:
        return out, rep
    rows = {}  # per numerics, each map bin's responses of every neuron where a drive shows them
    for numerics in ("chip", "float"):
        new_rows = chip_on_drive(out) if numerics == "chip" else pipeline.responses(out, counts, "float")
        old_rows = None
        if old_drives:
            old_rows = np.vstack([d.chip_responses(out) if numerics == "chip" else
                                  pipeline.responses(out, d.bin_counts(), "float") for d in old_drives])
        rows[numerics] = (old_rows if old_rows is not None and len(old_rows) == n_old_neurons else None,
                          new_rows if len(new_rows) == bins.n else None)
    at, how = cut_atlas(out, segment_places=segment_places, overlap=overlap, rows=rows, n_old=n_old_neurons,
                        source=f"{m.source} extended".strip())
    rep.update(segments=len(at.segments), segment_places=max(s.places for s in at.segments), overlap=at.overlap,
               segments_activity=how, old_rows_unchanged=pipeline.old_rows_unchanged(m, out),
               shape=list(at.segments[0].map.shape))
    return at, rep


def cut_atlas(full: PlaceMap, *, segment_places: int | None = None, overlap: int | None = None,
              rows: dict | None = None, n_old: int = 0, source: str = ""):
    """``full`` (a map of one neuron per place, perhaps too big for one chip) as an atlas of
    segment maps of at most ``segment_places`` places (default: as many as fit, the map's
    own layers), consecutive ones sharing ``overlap`` (default 2 L + 2); each segment the
    place layer's rows of its places (:func:`lensd.maps.pipeline.place_subset`), fit-checked.

    Calibration: the per-neuron statistics (the STDP kind's place mean and spread, the
    template kind's offsets) are sliced (exact: a neuron's responses do not depend on the
    others). ``place_activity`` — the place layer's total in each map bin, which on the
    chip is the segment's own neurons' — is summed over the segment's neurons from
    ``rows[numerics] = (old, new)``: each map bin's responses of every neuron (old: bins
    0..n_old-1, new: the rest; None where no drive shows them one bin per place); where
    missing it is estimated as the whole map's total times the segment's share of the
    neurons. Returns ``(atlas, "measured" | "estimated")``."""
    from lensd.core import experiences as exps
    from lensd.maps import atlas as core_atlas

    if exps.experience_of(full) is not None:
        raise TeachError("a map with experiences cannot be cut into atlas segments (a segment is a run of places "
                         "of one neuron each)")
    n = full.shape[2]
    L = full.sequence_length
    if segment_places is None:
        segment_places, overlap = _auto_segments(
            n, pipeline.max_places(0, 0, fits=lambda p: pipeline.place_fit(full, p).fits), overlap, L)
    ov = _atlas_overlap(int(segment_places), overlap, L)
    rows = rows or {}
    estimated = []

    def activity(prefix: str, numerics: str, a: int, b: int) -> np.ndarray | None:
        whole = full.calibration.get(prefix + "place_activity")
        old, new = rows.get(numerics, (None, None))
        out = np.full(b - a, np.nan)
        for i in range(a, b):
            src = (old, i) if i < n_old else (new, i - n_old)
            if src[0] is not None:
                out[i - a] = float(np.asarray(src[0])[src[1], a:b].sum())
        if np.isnan(out).any():
            if whole is None or len(whole) != n:
                return None
            estimated.append(prefix + "place_activity")
            out = np.where(np.isnan(out), np.asarray(whole, np.float64)[a:b] * (b - a) / n, out)
        return out.astype(np.float32)

    def make(r, places):
        a, b = int(r[0, 0]), int(r[-1, 0]) + 1
        seg = pipeline.place_subset(full, slice(a, b), places)
        for prefix, numerics in (("", "chip"), ("float_", "float")):
            if full.calibration.get(prefix + "place_activity") is None and not rows.get(numerics):
                continue
            act = activity(prefix, numerics, a, b)
            if act is not None:
                seg.calibration[prefix + "place_activity"] = act
        seg.training["calibration_bins"] = int(full.training.get("calibration_bins") or n)
        fit = chipmod.check_chip_fit(seg.chip, seg.preprocessing)
        if not fit.fits:
            raise TeachError(f"a segment of {b - a} places does not fit on Speck2f: " + "; ".join(fit.problems)
                             + " (fewer places per segment)")
        return seg

    at = core_atlas.build_atlas(np.arange(n)[:, None], make, segment_places=int(segment_places), overlap=ov,
                                places=list(full.places), source=source)
    return at, "estimated" if estimated else "measured"


def query_bins(m: PlaceMap, source, track: route.Track | None = None) -> tuple[Drive, np.ndarray, np.ndarray | None]:
    """A query drive as the daemon sees it: its input events, (bins, inputs) counts of the
    device's 1 s bins, and each bin's position (at its centre) where a track is given."""
    drive = read_drive(source, m.preprocessing)
    counts = drive.bin_counts()
    pos = None
    if track is not None:
        centres = drive.t0 + drive.bin_us * (np.arange(drive.n_bins) + 0.5)
        pos = track.at(centres)
    return drive, counts, pos


def reference_frames(m: PlaceMap, sources: list, tracks: list[route.Track | None] | None = None) -> np.ndarray:
    """(places, inputs) the frames ``m``'s places were trained on, rebuilt from the drives it
    was made from (``sources``, in the map's order; ``tracks`` their positions, needed for
    distance places): each drive through the map's front end, cut into places with the
    map's own spacing (``places_from``), as :func:`build_map` and :func:`extend` did. A map
    keeps no frames of its own, so this is what a SAD baseline compares queries with.
    TeachError when the drives do not make the map's places (a count that differs)."""
    how = m.training.get("places_from") or {"kind": "time", "spacing": 1.0}
    tracks = list(tracks or []) + [None] * (len(sources) - len(tracks or []))
    parts = []
    for src, tr in zip(sources, tracks):
        drive = read_drive(src, m.preprocessing)
        if how.get("kind") == "distance":
            if tr is None:
                raise TeachError(f"the map's places are every {how['spacing']:g} m of travel: its reference drive "
                                 f"{src} needs its positions (--reference-positions CSV)")
            bins = drive_places(drive, tr, every_m=float(how["spacing"]))
        else:
            bins = drive_places(drive, tr, every_s=float(how.get("spacing", 1.0)))
        parts.append(route.place_counts(drive.t, drive.idx, drive.n_inputs, bins, m.preprocessing.bin_us))
    frames = np.vstack(parts) if parts else np.zeros((0, m.shape[0]))
    if len(frames) != m.shape[2]:
        raise TeachError(f"the reference drive(s) make {len(frames)} places, the map has {m.shape[2]}: give the drive(s) "
                         "the map was made from, in order (and their positions if it was trained with them)")
    return frames


def place_positions(m: PlaceMap) -> np.ndarray:
    """(places, 2) positions of the map's places; TeachError if any has none."""
    from lensd.core.experiences import place_list

    places = place_list(m)
    missing = sum(p.position is None for p in places)
    if missing:
        raise TeachError(f"{missing} of the map's {len(places)} places have no position: "
                         "ground truth from positions needs a map trained with --positions")
    return np.array([p.position for p in places], dtype=np.float64)


def truth_from_positions(m: PlaceMap, query_xy: np.ndarray, tolerance_m: float | None = None) -> tuple[np.ndarray, float]:
    """(queries, places) ground truth within ``tolerance_m`` (default: 3 x the map's median
    place spacing) and the tolerance used."""
    pxy = place_positions(m)
    tol = route.default_tolerance_m(pxy) if tolerance_m is None else float(tolerance_m)
    if not (tol >= 0 and math.isfinite(tol)):
        raise TeachError(f"tolerance must be >= 0 metres, got {tolerance_m}")
    return route.position_truth(query_xy, pxy, tol), tol


def read_positions(path, *, origin: tuple[float, float] | None = None, recording=None, clock: str = "device",
                   anchor: route.ClockAnchor | None = None) -> route.Track:
    """A positions CSV file (see :func:`lensd.teach.route.parse_positions`), on the device clock
    of ``recording`` when one is given (see :func:`device_track`)."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise route.PositionsError(f"{path}: cannot read ({e})") from None
    track = route.parse_positions(text, origin=origin, where=str(path))
    if recording is None:
        return track
    return device_track(track, recording, clock, anchor=anchor, where=str(path))


def recording_span(source) -> tuple[int, int]:
    """First and last event time (device µs) of an event array or file, without reading
    a ``.npy`` recording whole (it is memory-mapped)."""
    from lensd.io.recording import open_events

    a = source if isinstance(source, np.ndarray) else open_events(source)
    if not len(a):
        raise TeachError(f"{'the events' if isinstance(source, np.ndarray) else source}: the recording holds no events")
    return int(a["t"][0]), int(a["t"][-1])


def device_track(track: route.Track, recording, clock: str = "auto", *, anchor: route.ClockAnchor | None = None,
                 where: str = "positions", span: tuple[int, int] | None = None) -> route.Track:
    """``track`` on the device clock of ``recording`` (an event file or array).

    ``clock``: ``"device"`` (the times are already device seconds), ``"wall"`` (unix
    seconds: converted with ``anchor``, default the recording's sidecar, see
    :func:`lensd.teach.route.read_anchor`) or ``"auto"`` (wall when the times look like unix
    epoch seconds, see :func:`lensd.teach.route.track_clock`). PositionsError when a wall track
    has no anchor, or when the track (after conversion) shares no time with the recording,
    saying both spans. ``span`` (first, last event µs) spares reading it from ``recording``
    (a recording still being written)."""
    which = route.track_clock(track, clock)
    if which == "wall":
        if anchor is None:
            if isinstance(recording, np.ndarray):
                raise route.PositionsError(f"{where}: wall-clock positions need a clock anchor, and an event array has no sidecar")
            anchor = route.read_anchor(recording)
        track = route.to_device_clock(track, anchor)
    lo, hi = recording_span(recording) if span is None else span
    route.check_overlap(track, lo, hi, where=where, clock=which, anchor=anchor)
    return track
