"""From a map and a bin of output spikes to a place estimate: the daemon's numerical heart.

Two pieces, both free of zenoh and of threads, so they are tested with arrays:

- :func:`prepare_map` turns a candidate ``.lensmap`` (bytes) into a :class:`LoadedMap`, or
  refuses it with a :class:`~lensd.io.mapfile.MapError` naming the reason. It checks
  everything the daemon will later do with the map — not only that the file parses — so
  that no map which passes here can stop the loop: sizes and ranges the front end and the
  matcher rely on, finite numbers, thresholds that cannot make a neuron fire without end,
  and messages that fit on the bus. What depends on the device (its sensor, its input
  count, the chip's memory) the device checks in ``load_map``, also before the swap.
- :class:`Localiser` holds the one :class:`LoadedMap` in use — swapped in by a single
  assignment, so readers on other threads see the old map or the new one, never a mix —
  and turns each closed bin into an :class:`Estimate` that the daemon only publishes.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from lensd.bus import protocol
from lensd.config import MatcherConfig
from lensd.core import experiences
from lensd.core.chip import count_spikes
from lensd.core.matching import MAX_SEQUENCE_LENGTH, OnlineMatcher, matcher_for_map  # noqa: F401 - re-exported
from lensd.errors import describe
from lensd.io import mapfile
from lensd.io.mapfile import MapError, PlaceMap
from lensd.maps import pipeline

#: Longest matching sequence a map or the configuration may ask for: 10 minutes of 1 s
#: bins. The online matcher keeps L x places floats and costs O(L x places) per bin, so
#: this bounds both (641 places: 3 MB, well under a millisecond per bin).
#: Largest sensor a map may describe. Speck2f's is 128x128; a DAVIS346 (the Brisbane
#: recordings' camera) is 346x260. The front end's lookup table is sized by the sensor.
MAX_SENSOR_SIDE = 1024
#: Place indices travel as uint16 in spike records.
MAX_PLACES = 65535
#: A place name goes into every place message: keep it to something a terminal shows.
MAX_NAME_CHARS = 256
#: Bin lengths the daemon can run: the paper's 1 s, and anything from 10 ms to a minute.
BIN_US_RANGE = (10_000, 60_000_000)


@dataclass(frozen=True)
class LoadedMap:
    """A validated map with everything the daemon derives from it, computed once.

    ``origin`` is where it came from (a file path, ``"demo"`` or ``"remote"``);
    ``summary`` is the map summary of status and map events, ``info`` the body of the
    ``map`` query's ``lensd.mapinfo/1`` reply — both checked to fit in a message.
    The matcher is the one part with state; it belongs to this map alone.
    """

    map: PlaceMap
    data: bytes
    map_id: str
    origin: str
    summary: dict[str, Any]
    info: dict[str, Any]
    matcher: OnlineMatcher
    loaded_stamp: float = field(default_factory=time.time)
    #: an atlas's segment: the parsed atlas (every segment validated) and which one this is
    atlas: Any = None
    segment: int | None = None

    @property
    def first(self) -> int:
        """The atlas place of this map's place 0 (0 for a plain map)."""
        return 0 if self.atlas is None else self.atlas.segments[self.segment].first

    @property
    def places(self) -> int:
        """Places (a place with several experiences counts once)."""
        return experiences.n_places(self.map)

    @property
    def neurons(self) -> int:
        """Output neurons: what the chip counts spikes of."""
        return self.map.shape[2]


@dataclass(frozen=True)
class Estimate(protocol.PlaceMessage):
    """One bin's answer: the ``lensd.place/1`` message (:class:`lensd.bus.protocol.PlaceMessage`)
    and what the daemon's outputs want beside it."""

    #: the best place and its score even while warming up (for a pose track that wants
    #: to start early); not published in the place message
    candidate: int | None = None
    #: on an atlas: the first atlas place of the segment in use (``segment``, ``atlas_place``
    #: and ``atlas_id`` are message fields)
    first: int = 0


# --- validation -----------------------------------------------------------------------------

def sequence_length(m: PlaceMap, cfg: MatcherConfig) -> int:
    """The matching sequence length for ``m``: the configuration's, else the map's own."""
    if cfg.sequence_length:
        return int(cfg.sequence_length)
    return m.sequence_length


def new_matcher(m: PlaceMap, cfg: MatcherConfig) -> OnlineMatcher:
    """The one place the daemon's matcher is built: from the map and the configuration
    (:func:`lensd.core.matching.matcher_for_map`: ``matcher.kind``, else the map's own kind)."""
    try:
        return matcher_for_map(m, kind=cfg.kind, length=sequence_length(m, cfg), top_k=cfg.top_k)
    except ValueError as e:  # e.g. a map whose matching.kind is unknown
        raise MapError(f"cannot build its matcher: {e}") from None


def check_usable(m: PlaceMap) -> None:
    """Refuse (MapError) a parsed map that the daemon could not run to the end.

    The file format already guarantees shapes and types; this adds the ranges the
    front end, the software chip and the messages rely on.
    """
    try:
        experiences.experience_of(m)
    except experiences.ExperienceError as e:
        raise MapError(str(e)) from None
    inputs, features, places = m.shape
    if places > MAX_PLACES:
        raise MapError(f"{places} places: at most {MAX_PLACES}")
    pre = m.preprocessing
    sw, sh = pre.sensor_size
    if sw > MAX_SENSOR_SIDE or sh > MAX_SENSOR_SIDE:
        raise MapError(f"preprocessing.sensor_size {sw}x{sh} is larger than any supported sensor "
                       f"(at most {MAX_SENSOR_SIDE}x{MAX_SENSOR_SIDE}; Speck2f is 128x128)")
    if not BIN_US_RANGE[0] <= pre.bin_us <= BIN_US_RANGE[1]:
        raise MapError(f"preprocessing.bin_us {pre.bin_us} is outside {BIN_US_RANGE[0]}..{BIN_US_RANGE[1]}")
    if pre.hot_pixel_hz is not None and not (math.isfinite(pre.hot_pixel_hz) and pre.hot_pixel_hz > 0):
        raise MapError(f"preprocessing.hot_pixel_hz must be a positive finite rate, got {_show(pre.hot_pixel_hz)}")
    net = m.network
    for name in ("w_feat", "w_out", "thr_feat", "thr_out"):
        a = getattr(net, name, None)
        if a is not None and not np.all(np.isfinite(a)):
            raise MapError(f"network.{name} has non-finite values")
    if not (math.isfinite(net.input_scale) and net.input_scale > 0):
        raise MapError(f"network.input_scale must be positive and finite, got {_show(net.input_scale)}")
    for layer in m.chip.layers:
        if layer.thr.size and int(np.min(layer.thr)) < 1:
            # a threshold of 0 or less fires on every step without bound
            raise MapError(f"chip layer {layer.name!r}: thresholds must be >= 1, got {int(np.min(layer.thr))}")
        if not -32768 <= int(layer.vmin) <= 0:
            raise MapError(f"chip layer {layer.name!r}: lower bound {layer.vmin} must be in -32768..0")
        if not 0 <= int(layer.leak) <= 32767:
            raise MapError(f"chip layer {layer.name!r}: leak {layer.leak} must be in 0..32767")
        if not (math.isfinite(layer.scale) and layer.scale > 0):
            raise MapError(f"chip layer {layer.name!r}: weight scale must be positive and finite")
    cal = m.calibration or {}
    for k, v in cal.items():
        a = np.asarray(v)
        if a.dtype.kind in "fiu" and not np.all(np.isfinite(a)):
            raise MapError(f"calibration.{k} has non-finite values")
    std = cal.get("place_std")
    if std is not None and np.any(np.asarray(std) <= 0):
        raise MapError("calibration.place_std must be > 0 for every place")
    for p in m.places:
        if p.name is not None:
            if len(p.name) > MAX_NAME_CHARS:
                raise MapError(f"place {p.index}: name of {len(p.name)} characters (at most {MAX_NAME_CHARS})")
    min_spikes = m.matching.get("min_spikes")
    if min_spikes is not None and (isinstance(min_spikes, bool) or not isinstance(min_spikes, (int, np.integer))
                                   or not 0 <= int(min_spikes) <= 2**31):
        raise MapError(f"matching.min_spikes must be a non-negative integer, got {_show(min_spikes)}")


def prepare_map(data: bytes, origin: str, cfg: MatcherConfig, *, max_bytes: int = mapfile.DEFAULT_MAX_BYTES) -> LoadedMap:
    """Parse and validate ``data`` for the daemon; MapError with the reason if unusable."""
    m = mapfile.loads(data, max_bytes=max_bytes)
    check_usable(m)
    matcher = new_matcher(m, cfg)
    map_id = m.map_id  # computed from the serialisation: once per map, not per bin
    summary = protocol.map_summary(map_id=map_id, places=experiences.n_places(m), shape=m.shape, source=origin,
                                   bytes=len(data), sequence_length=matcher.length)
    info = dict(summary, **map_details(m))
    _check_fits_message(protocol.SCHEMA_MAPINFO, info, "its description (map query reply)")
    # the status message carries the summary beside everything else: leave room for that
    _check_fits_message(protocol.SCHEMA_MAP, protocol.map_event_body(event="loaded", origin=origin[:4096],
                                                                    map_id=map_id, map=summary), "its map event")
    longest = max((len(p.name) for p in m.places if p.name), default=0)
    if longest:
        probe = next(p for p in m.places if p.name and len(p.name) == longest)
        _check_fits_message(protocol.SCHEMA_PLACE, protocol.place_body(
            bin=0, bin_start_us=0, bin_end_us=1, status="ok", place=probe.index, name=probe.name,
            position=probe.position, score=0.0, margin=0.0, top_k=[(0, 0.0)] * cfg.top_k,
            sequence_length=matcher.length, map_id=map_id), "a place message")
    return LoadedMap(map=m, data=bytes(data), map_id=map_id, origin=origin, summary=summary, info=info, matcher=matcher)


def prepare_segment(atlas, k: int, origin: str, cfg: MatcherConfig, *,
                    max_bytes: int = mapfile.DEFAULT_MAX_BYTES) -> LoadedMap:
    """Segment ``k`` of a parsed (validated) atlas, ready to swap in: a map with the atlas's
    fields in its summary (``atlas_id``, ``segment``, ``segments``, ``segment_first``,
    ``atlas_places``)."""
    seg = atlas.segments[k]
    lm = prepare_map(seg.data, origin, cfg, max_bytes=max_bytes)
    extra = {"atlas_id": atlas.atlas_id, "segment": int(k), "segments": len(atlas.segments),
             "segment_first": int(seg.first), "atlas_places": int(atlas.places)}
    return replace(lm, atlas=atlas, segment=int(k), summary=dict(lm.summary, **extra), info=dict(lm.info, **extra))


def map_details(m: PlaceMap) -> dict[str, Any]:
    """The documented extra fields of ``lensd.mapinfo/1`` (docs/protocol.md)."""
    s = mapfile.summary(m)
    return {
        "format_version": s["format_version"],
        "neuron": s["neuron"],
        "named_places": s["named_places"],
        "places_with_position": s["places_with_position"],
        "trained_from": s["source"],
        "created": s["created"],
        "preprocessing": s["preprocessing"],
        "matching": s["matching"],
        "training": s["training"],
    }


def with_matcher_settings(loaded: LoadedMap, cfg: MatcherConfig) -> LoadedMap:
    """The same map with a matcher built from (new) settings: SIGHUP without a new map."""
    matcher = new_matcher(loaded.map, cfg)
    summary = dict(loaded.summary, sequence_length=matcher.length)
    return replace(loaded, matcher=matcher, summary=summary, info=dict(loaded.info, sequence_length=matcher.length))


def _check_fits_message(schema: str, body: dict[str, Any], what: str) -> None:
    msg = protocol.stamp(body, schema, "r" * 64, 2**63 - 1)
    try:
        protocol.encode(msg)
    except protocol.ProtocolError as e:
        raise MapError(f"the map's metadata makes {what} unsendable: {describe(e, 200)}") from None
    except (OverflowError, ValueError, TypeError) as e:  # msgpack: integers beyond 64 bits
        raise MapError(f"the map's metadata cannot be encoded for {what}: {describe(e, 200)}") from None


def _show(v: object) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:39] + "…"


# --- the localiser --------------------------------------------------------------------------

class Localiser:
    """Bins of output spikes in, place estimates out, for whichever map is loaded.

    Not thread-safe for writers: the daemon's loop thread is the only one that swaps or
    closes bins. Other threads may read :attr:`loaded` (one attribute read).
    """

    def __init__(self, cfg: MatcherConfig):
        self.cfg = cfg
        self.loaded: LoadedMap | None = None

    def swap(self, loaded: LoadedMap) -> LoadedMap | None:
        """Make ``loaded`` the map in use, its matcher empty; return the previous one."""
        loaded.matcher.reset()
        previous, self.loaded = self.loaded, loaded
        return previous

    def reset(self) -> None:
        """Forget the sequence so far (the device restarted, the robot was moved); what the
        matcher learnt of the map and the world (the paced matcher's place background) stays."""
        if self.loaded is not None:
            self.loaded.matcher.forget_sequence()

    def close_bin(self, spikes: np.ndarray, t0: int, bin_us: int, *, bin_index: int, input_events: int = 0) -> Estimate:
        """Count the bin's spikes per place, score them, push them through the matcher."""
        lm = self.loaded
        if lm is None:
            raise RuntimeError("no map loaded")
        m = lm.map
        n = lm.places
        counts = count_spikes(spikes, lm.neurons, t0, bin_us, 1)[0]
        total = int(counts.sum())
        estimate = total >= self.cfg.min_spikes
        if estimate:
            single = pipeline.scores(m, counts[None, :].astype(np.float64), "chip")[0]
        else:
            single = np.zeros(n)  # votes for nobody, keeps the sequence aligned
        match = lm.matcher.push(single, activity=float(total))  # the flexible matcher's gate
        if not estimate:
            status = "no_estimate"
        else:
            status = "warming_up" if match.warming_up else "ok"
        ok = status == "ok"
        p = experiences.place_list(m)[match.place] if ok else None
        return Estimate(
            bin=bin_index, bin_start_us=int(t0), bin_end_us=int(t0 + bin_us), status=status,
            place=match.place if ok else None, name=p.name if p else None,
            position=p.position if p else None,
            score=match.score if ok else None, margin=match.margin if ok else None,
            top_k=tuple(match.top_k) if ok else (), warmup=match.warming_up, bins_seen=match.bins,
            sequence_length=lm.matcher.length, spikes=total, map_id=lm.map_id, input_events=int(input_events),
            candidate=match.place if estimate else None,
            segment=lm.segment, first=lm.first, atlas_id=None if lm.atlas is None else lm.atlas.atlas_id,
            atlas_place=match.place + lm.first if ok and lm.atlas is not None else None,
        )
