"""What lensd says on the bus: key names, message schemas, msgpack encoding.

Every payload is a msgpack map with a five-field header (``schema``, ``robot_id``,
``seq``, ``stamp``, ``mono``) and the fields of its schema; docs/protocol.md is the
reference for users. This module is both sides of it: builders that the daemon calls,
and :func:`decode`, which a subscriber calls on bytes from the network.

Why a validating decoder: the bus is shared, anyone can publish on ``lensd/**``, and a
watch client or a fleet dashboard must survive a truncated, foreign or future message.
So :func:`decode` never raises anything but :class:`ProtocolError`, and that error
says which of a few specific things is wrong (``reason``) and where (``field``).

Why validation on the sending side too: :func:`encode` checks every message against
its schema before it leaves, so a daemon bug shows up as an exception in the daemon
rather than as a broken message in every client. Unknown extra fields are allowed on
both sides: that is how schemas grow without a version bump (see docs/protocol.md).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, Iterable, Mapping, Sequence

import msgpack

from lensd.core.text import bad_text_path
from lensd.errors import DataError

# --- names -----------------------------------------------------------------------------

SCHEMA_PLACE = "lensd.place/1"
SCHEMA_POSE = "lensd.pose/1"
SCHEMA_POWER = "lensd.power/1"
SCHEMA_STATUS = "lensd.status/1"
SCHEMA_MAP = "lensd.map/1"
SCHEMA_MAPINFO = "lensd.mapinfo/1"
SCHEMA_ERROR = "lensd.error/1"
SCHEMA_TEACH = "lensd.teach/1"

MSGPACK = "application/msgpack"
OCTET_STREAM = "application/octet-stream"

# Key names below <prefix>/<robot_id>/
KEY_PLACE = "place"
KEY_POSE = "pose"
KEY_POWER = "power"
KEY_POWER_HOST = "power/host"
KEY_STATUS = "status"
KEY_MAP = "map"
KEY_MAP_EVENT = "map/event"
KEY_MAP_LOAD = "map/load"
KEY_MAP_TEACH = "map/teach"
KEY_ALIVE = "alive"

MAX_MESSAGE_BYTES = 64 * 1024
"""Largest msgpack message accepted. Real ones are well under 4 KiB (a place message
with top_k = 50 is about 1 KiB); the limit stops a hostile publisher from making a
subscriber allocate without bound. Raw map bytes (``map?format=bytes``) are not
messages and are not subject to it."""

PLACE_STATUS = ("ok", "no_estimate", "warming_up")
POSE_STATUS = ("tracking", "lost", "initialising")
POSE_UNITS = ("m", "places")
#: what became of the bin's place estimate in the pose track (``measurement.reason``)
POSE_REASONS = ("accepted", "gated", "no_estimate", "collecting", "initialised", "seeded")
DAEMON_STATE = ("starting", "running", "reloading", "stopping")
MAP_EVENT = ("loaded", "rejected", "teach_started", "teach_progress", "teach_built", "teach_failed", "segment",
             "relocalised")
TEACH_STATE = ("idle", "recording", "building", "done", "failed")
SPECK_TRACKS = ("io", "ram", "logic", "vddd", "vdda")


def encoding_for(schema: str) -> str:
    """The zenoh encoding string of a message: ``application/msgpack;<schema>``."""
    return f"{MSGPACK};{schema}"


def schema_from_encoding(encoding: str) -> str | None:
    """The schema named in an encoding string, or None if it is not one of ours."""
    base, sep, schema = str(encoding).partition(";")
    return schema if base == MSGPACK and sep and schema else None


def key(prefix: str, robot_id: str, name: str) -> str:
    """``<prefix>/<robot_id>/<name>``, e.g. ``lensd/r1/place``."""
    return f"{prefix}/{robot_id}/{name}"


def parse_key(prefix: str, key_expr: str) -> tuple[str, str] | None:
    """Split ``lensd/r1/map/event`` into ``("r1", "map/event")``; None if not below prefix."""
    head = prefix + "/"
    if not key_expr.startswith(head):
        return None
    rest = key_expr[len(head):]
    robot, sep, name = rest.partition("/")
    if not robot or not sep or not name:
        return None
    return robot, name


# --- errors ----------------------------------------------------------------------------

NOT_MSGPACK = "not_msgpack"
NOT_MAP = "not_map"
MISSING_FIELD = "missing_field"
BAD_TYPE = "bad_type"
BAD_VALUE = "bad_value"
UNKNOWN_SCHEMA = "unknown_schema"
SCHEMA_MISMATCH = "schema_mismatch"
TOO_LARGE = "too_large"


class ProtocolError(DataError):
    """A payload is not a valid lensd message. ``reason`` is one of the constants above
    (``"not_msgpack"``, ``"missing_field"``, ...); ``field`` the dotted field, if any."""

    def __init__(self, reason: str, detail: str, field: str | None = None) -> None:
        where = f" at {field!r}" if field else ""
        super().__init__(f"{reason}{where}: {detail}")
        self.reason = reason
        self.field = field
        self.detail = detail


# --- field specs -----------------------------------------------------------------------
# A spec is a function (value, path) that raises ProtocolError or returns None.

Spec = Callable[[Any, str], None]


def _bad(path: str, want: str, value: Any) -> ProtocolError:
    return ProtocolError(BAD_TYPE, f"expected {want}, got {type(value).__name__}", path)


def _int(value: Any, path: str) -> None:
    if not isinstance(value, int) or isinstance(value, bool):
        raise _bad(path, "an integer", value)


def _uint(value: Any, path: str) -> None:
    _int(value, path)
    if value < 0:
        raise ProtocolError(BAD_VALUE, f"expected an integer >= 0, got {value}", path)


def _float(value: Any, path: str) -> None:
    # msgpack writers in other languages may send 3 for 3.0: accept ints for floats.
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise _bad(path, "a number", value)


def _str(value: Any, path: str) -> None:
    if not isinstance(value, str):
        raise _bad(path, "a string", value)


def _bool(value: Any, path: str) -> None:
    if not isinstance(value, bool):
        raise _bad(path, "a boolean", value)


def _opt(spec: Spec) -> Spec:
    def check(value: Any, path: str) -> None:
        if value is not None:
            spec(value, path)

    return check


def _one_of(options: Sequence[str]) -> Spec:
    def check(value: Any, path: str) -> None:
        _str(value, path)
        if value not in options:
            raise ProtocolError(BAD_VALUE, f"expected one of {', '.join(options)}; got {value!r}", path)

    return check


def _list_of(item: Spec, lengths: Iterable[int] | None = None) -> Spec:
    allowed = tuple(lengths) if lengths is not None else None

    def check(value: Any, path: str) -> None:
        if not isinstance(value, (list, tuple)):
            raise _bad(path, "an array", value)
        if allowed is not None and len(value) not in allowed:
            raise ProtocolError(BAD_VALUE, f"expected {' or '.join(map(str, allowed))} items, got {len(value)}", path)
        for i, v in enumerate(value):
            item(v, f"{path}[{i}]")

    return check


_xy = _list_of(_float, (2,))


def _top_entry(value: Any, path: str) -> None:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ProtocolError(BAD_TYPE, "expected [place_index, score]", path)
    _uint(value[0], path + "[0]")
    _float(value[1], path + "[1]")


def _dict_of(valspec: Spec) -> Spec:
    def check(value: Any, path: str) -> None:
        if not isinstance(value, Mapping):
            raise _bad(path, "a map", value)
        for k, v in value.items():
            if not isinstance(k, str):
                raise ProtocolError(BAD_TYPE, "map keys must be strings", path)
            valspec(v, f"{path}.{k}")

    return check


def _power_source(value: Any, path: str) -> None:
    _str(value, path)
    if value not in ("speck", "model", "host") and not (value.startswith("replay:") and len(value) > 7):
        raise ProtocolError(BAD_VALUE, f"expected speck, model, host or replay:<file>; got {value!r}", path)


Fields = Mapping[str, "tuple[Spec, bool]"]  # name -> (spec, required)


def _map(fields: Fields) -> Spec:
    def check(value: Any, path: str) -> None:
        if not isinstance(value, Mapping):
            raise _bad(path, "a map", value)
        _check_fields(value, fields, path + ".")

    return check


def _check_fields(msg: Mapping[str, Any], fields: Fields, prefix: str = "") -> None:
    for name, (spec, required) in fields.items():
        if name not in msg:
            if required:
                raise ProtocolError(MISSING_FIELD, "required field is missing", prefix + name)
            continue
        spec(msg[name], prefix + name)


R, O = True, False  # required, optional

HEADER: Fields = {
    "schema": (_str, R),
    "robot_id": (_str, R),
    "seq": (_uint, R),
    "stamp": (_float, R),
    "mono": (_float, R),
}

MAP_SUMMARY: Fields = {
    "map_id": (_str, R),
    "places": (_uint, R),
    "shape": (_list_of(_uint, (3,)), R),  # [inputs, features, places]
    "source": (_str, R),
    "bytes": (_uint, O),
    "loaded_stamp": (_float, O),
    "sequence_length": (_uint, O),
    # an atlas's segment (docs/protocol.md, "Atlases")
    "atlas_id": (_str, O),
    "segment": (_uint, O),
    "segments": (_uint, O),
    "segment_first": (_uint, O),
    "atlas_places": (_uint, O),
}

# What a teach reports: its state, and whatever is known so far.
TEACH_FIELDS: Fields = {
    "state": (_one_of(TEACH_STATE), R),
    "extend": (_bool, R),
    "seconds": (_float, R),  # device seconds recorded
    "events": (_uint, R),  # sensor events recorded
    "places": (_opt(_uint), O),
    "stage": (_opt(_str), O),  # building: "features", "places", "calibration", ...
    "done": (_opt(_uint), O),  # building: progress within the stage
    "total": (_opt(_uint), O),
    "map_id": (_opt(_str), O),  # an atlas: its first segment's map
    "segments": (_opt(_uint), O),  # the teach made an atlas of this many segment maps
    "atlas_id": (_opt(_str), O),
    "file": (_opt(_str), O),
    "loaded": (_opt(_bool), O),
    "reason": (_opt(_str), O),
    "build_s": (_opt(_float), O),
    "positions": (_opt(_uint), O),  # rows recorded from the ROS 2 positions topic (start positions_topic=)
    "bytes": (_opt(_uint), O),  # recording: bytes written so far
    "bytes_per_s": (_opt(_float), O),
    "free_bytes": (_opt(_int), O),  # free space on the recording's disk (-1: unknown)
    "minutes_left": (_opt(_float), O),  # at this rate, before recording.min_free_mb
    "stopped": (_opt(_str), O),  # why the recording ended before a stop (the free-space floor)
}

def _field(spec: Spec, required: bool = True, default: Any = dataclasses.MISSING) -> Any:
    """A message field: its check and whether a body must carry it (``metadata``)."""
    return dataclasses.field(default=default, metadata={"spec": spec, "required": required})


@dataclasses.dataclass(frozen=True)
class PlaceMessage:
    """The ``lensd.place/1`` body: one bin's place estimate (docs/protocol.md names every
    field). The one definition of the message: :data:`BODIES` checks against its fields,
    :func:`place_body` builds from it, and the daemon's estimate is one of it.

    Optional fields (``required=False``) are left out of the body while None.
    """

    bin: int = _field(_uint)
    bin_start_us: int = _field(_int)
    bin_end_us: int = _field(_int)
    status: str = _field(_one_of(PLACE_STATUS))
    place: int | None = _field(_opt(_uint), default=None)
    name: str | None = _field(_opt(_str), default=None)
    position: Sequence[float] | None = _field(_opt(_xy), default=None)
    score: float | None = _field(_opt(_float), default=None)
    margin: float | None = _field(_opt(_float), default=None)
    top_k: Sequence[Sequence[float]] = _field(_list_of(_top_entry), default=())  # [(index, score)], best first
    warmup: bool = _field(_bool, default=False)
    bins_seen: int = _field(_uint, default=0)
    sequence_length: int = _field(_uint, default=1)
    spikes: int = _field(_uint, default=0)
    map_id: str | None = _field(_opt(_str), default=None)
    input_events: int | None = _field(_uint, required=False, default=None)
    latency_ms: float | None = _field(_float, required=False, default=None)
    # on an atlas (docs/protocol.md, "Atlases"): the segment in use, the atlas-wide place
    segment: int | None = _field(_uint, required=False, default=None)
    atlas_place: int | None = _field(_uint, required=False, default=None)
    atlas_id: str | None = _field(_str, required=False, default=None)

    def body(self, **extra: Any) -> dict[str, Any]:
        """The checked body, with ``extra`` fields set (a field given twice: ``extra`` wins)."""
        values = {f.name: getattr(self, f.name) for f in _message_fields(type(self))}
        values.update(extra)
        body = {k: v for k, v in values.items() if v is not None or PLACE_FIELDS.get(k, (None, True))[1]}
        if body.get("position") is not None:
            body["position"] = [float(body["position"][0]), float(body["position"][1])]
        body["top_k"] = [[int(i), float(s)] for i, s in body.get("top_k", ())]
        _check_body(SCHEMA_PLACE, body)
        return body


def _message_fields(cls: type) -> list[dataclasses.Field]:
    """The dataclass fields of ``cls`` that are message fields (a subclass may add others)."""
    return [f for f in dataclasses.fields(cls) if "spec" in f.metadata]


PLACE_FIELDS: Fields = {f.name: (f.metadata["spec"], f.metadata["required"]) for f in _message_fields(PlaceMessage)}


BODIES: dict[str, Fields] = {
    SCHEMA_PLACE: PLACE_FIELDS,
    SCHEMA_POSE: {
        "status": (_one_of(POSE_STATUS), R),
        "position": (_opt(_xy), R),
        "velocity": (_opt(_xy), R),
        "covariance": (_opt(_list_of(_float, (4, 16))), R),
        "heading": (_opt(_float), O),
        "heading_var": (_opt(_float), O),
        "place": (_opt(_float), R),
        "units": (_one_of(POSE_UNITS), O),
        "along": (_opt(_float), O),
        "along_velocity": (_opt(_float), O),
        "along_covariance": (_opt(_list_of(_float, (4,))), O),
        "measurement": (_opt(_map({
            "place": (_opt(_uint), R),
            "reason": (_one_of(POSE_REASONS), R),
            "mahalanobis": (_opt(_float), R),
            "sigma": (_opt(_float), R),
            "inlier_probability": (_opt(_float), O),
        })), O),
        "map_id": (_opt(_str), R),
        "since_fix_s": (_opt(_float), O),
        "bin": (_uint, O),
        "segment": (_uint, O),
    },
    SCHEMA_POWER: {
        "tracks": (_dict_of(_float), R),
        "total_w": (_float, R),
        "source": (_power_source, R),
        "period_s": (_float, R),
        "samples": (_uint, O),
    },
    SCHEMA_STATUS: {
        "state": (_one_of(DAEMON_STATE), R),
        "device": (_map({"backend": (_str, R), "name": (_str, R), "detail": (_opt(_str), R)}), R),
        "map": (_opt(_map(MAP_SUMMARY)), R),
        "rates": (
            _map({
                "bins_per_s": (_float, R),
                "input_events_per_s": (_float, R),
                "output_spikes_per_s": (_float, R),
            }),
            R,
        ),
        "counters": (
            _map({
                name: (_uint, R)
                for name in ("bins", "estimates", "no_estimates", "maps_loaded", "maps_rejected", "errors")
            }),
            R,
        ),
        "last_error": (_opt(_str), R),
        "uptime_s": (_float, R),
        "version": (_str, R),
        "bus": (_dict_of(_uint), O),
        # what this daemon allows over the bus: map/teach, map/load (absent from older daemons)
        "features": (_map({"teach": (_bool, R), "remote_load": (_bool, R)}), O),
        "track": (_map({"enabled": (_bool, R), "status": (_opt(_str), R), "reason": (_opt(_str), R)}), O),
        "teach": (_map(TEACH_FIELDS), O),
    },
    SCHEMA_MAP: {
        "event": (_one_of(MAP_EVENT), R),
        "map_id": (_opt(_str), R),
        "origin": (_str, R),
        "reason": (_opt(_str), R),
        "swap_ms": (_opt(_float), R),
        "map": (_opt(_map(MAP_SUMMARY)), O),
        "teach": (_map(TEACH_FIELDS), O),
        "previous_segment": (_opt(_uint), O),
        "relocalisation": (_map({"state": (_str, R), "searches": (_uint, R)}), O),
    },
    SCHEMA_TEACH: dict(TEACH_FIELDS),
    SCHEMA_MAPINFO: dict(MAP_SUMMARY),
    SCHEMA_ERROR: {
        "error": (_str, R),
        "reason": (_str, R),
        "key": (_str, R),
    },
}
SCHEMAS = frozenset(BODIES)


# --- encoding and decoding -------------------------------------------------------------


def to_plain(obj: Any) -> Any:
    """numpy scalars and arrays, tuples -> plain Python, so msgpack can pack them and
    the validator sees the types it expects (the daemon's numbers are often numpy)."""
    if isinstance(obj, Mapping):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, (str, bytes, bool, int, float)) or obj is None:
        return obj
    tolist = getattr(obj, "tolist", None)  # numpy scalar or array
    if callable(tolist):
        return to_plain(tolist())
    return obj


def validate(msg: Mapping[str, Any], expected_schema: str | None = None) -> None:
    """Raise :class:`ProtocolError` unless ``msg`` is a valid message (header + body)."""
    if not isinstance(msg, Mapping):
        raise ProtocolError(NOT_MAP, f"expected a map, got {type(msg).__name__}")
    for k in msg:
        if not isinstance(k, str):
            raise ProtocolError(BAD_TYPE, f"field names must be strings, got {type(k).__name__}")
    _check_fields(msg, HEADER)
    schema = msg["schema"]
    if schema not in SCHEMAS:
        known = sorted(s for s in SCHEMAS if s.split("/")[0] == schema.split("/")[0])
        hint = f" (this version understands {known[0]})" if known else ""
        raise ProtocolError(UNKNOWN_SCHEMA, f"unknown schema {schema!r}{hint}", "schema")
    if expected_schema is not None and schema != expected_schema:
        raise ProtocolError(SCHEMA_MISMATCH, f"expected {expected_schema!r}, got {schema!r}", "schema")
    _check_fields(msg, BODIES[schema])
    where = bad_text_path(dict(msg))
    if where is not None:  # msgpack would refuse it at encode: a message half-sent is worse than none
        raise ProtocolError(BAD_VALUE, "not valid UTF-8 text (it holds a lone surrogate)", where)


def stamp(
    body: Mapping[str, Any],
    schema: str,
    robot_id: str,
    seq: int,
    *,
    wall: float | None = None,
    mono: float | None = None,
) -> dict[str, Any]:
    """Header + body as one plain dict, header first (header fields win over any in
    ``body``). ``wall``/``mono`` default to now."""
    msg: dict[str, Any] = {
        "schema": schema,
        "robot_id": robot_id,
        "seq": int(seq),
        "stamp": time.time() if wall is None else float(wall),
        "mono": time.monotonic() if mono is None else float(mono),
    }
    for k, v in to_plain(dict(body)).items():
        if k not in msg:
            msg[k] = v
    return msg


def encode(msg: Mapping[str, Any]) -> bytes:
    """Validate and pack a full message (see :func:`stamp`)."""
    plain = to_plain(msg)
    validate(plain)
    data = msgpack.packb(plain, use_bin_type=True)
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(TOO_LARGE, f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    return data


def decode(payload: bytes, expected_schema: str | None = None, *, max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """Unpack and validate one message; raises only :class:`ProtocolError`."""
    try:
        size = len(payload)
    except TypeError:
        raise ProtocolError(NOT_MSGPACK, f"payload is {type(payload).__name__}, not bytes") from None
    if size > max_bytes:
        raise ProtocolError(TOO_LARGE, f"{size} bytes > {max_bytes}")
    if size == 0:
        raise ProtocolError(NOT_MSGPACK, "empty payload")
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types
        raise ProtocolError(NOT_MSGPACK, f"{type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(NOT_MAP, f"expected a map, got {type(obj).__name__}")
    validate(obj, expected_schema)
    return obj


def wants_map_bytes(params: Mapping[str, str]) -> bool:
    """Whether a ``map`` query asks for the raw .lensmap file rather than the summary:
    ``map?format=bytes`` or ``map?bytes=1`` (also ``bytes=true``, bare ``bytes``)."""
    return params.get("format") == "bytes" or params.get("bytes", "0").lower() in ("1", "true", "yes", "")


def error_body(error: str, reason: str, key_expr: str) -> dict[str, Any]:
    """The body of a ``lensd.error/1`` query error reply."""
    return {"error": error, "reason": reason, "key": key_expr}


# --- builders --------------------------------------------------------------------------
# Each returns a body (no header); the bus publisher stamps and encodes it. Keyword-only
# so that a call reads like the message it builds.


def place_body(**fields: Any) -> dict[str, Any]:
    """A ``lensd.place/1`` body from its fields by name (:class:`PlaceMessage`); fields it
    does not declare are carried as they are and checked with the rest."""
    names = {f.name for f in dataclasses.fields(PlaceMessage)}
    extra = {k: fields.pop(k) for k in list(fields) if k not in names}
    return PlaceMessage(**fields).body(**extra)


def pose_body(
    *,
    status: str,
    position: Sequence[float] | None = None,
    velocity: Sequence[float] | None = None,
    covariance: Sequence[float] | None = None,
    place: float | None = None,
    map_id: str | None = None,
    heading: float | None = None,
    heading_var: float | None = None,
    units: str = "places",
    along: float | None = None,
    along_velocity: float | None = None,
    along_covariance: Sequence[float] | None = None,
    measurement: Mapping[str, Any] | None = None,
    since_fix_s: float | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """A ``lensd.pose/1`` body; ``covariance`` row-major, 2x2 (position) or 4x4
    (position and velocity: x, y, vx, vy); ``along_covariance`` the 2x2 of (along,
    along_velocity). ``measurement``: the bin's place estimate and what the track did with
    it (``{"place", "reason", "mahalanobis", "sigma"}``)."""
    body = {
        "status": status,
        "position": None if position is None else [float(v) for v in position],
        "velocity": None if velocity is None else [float(v) for v in velocity],
        "covariance": None if covariance is None else [float(v) for v in _flatten(covariance)],
        "place": None if place is None else float(place),
        "units": units,
        "measurement": dict(measurement) if measurement is not None else
        {"place": None, "reason": "no_estimate", "mahalanobis": None, "sigma": None},
        "map_id": map_id,
        "since_fix_s": None if since_fix_s is None else float(since_fix_s),
    }
    # the track's along-route state and heading: sent when there is one (optional fields)
    for name, v in (("heading", heading), ("heading_var", heading_var), ("along", along),
                    ("along_velocity", along_velocity)):
        if v is not None:
            body[name] = float(v)
    if along_covariance is not None:
        body["along_covariance"] = [float(v) for v in _flatten(along_covariance)]
    body.update(extra)
    _check_body(SCHEMA_POSE, body)
    return body


def power_body(*, tracks: Mapping[str, float], source: str, period_s: float, total_w: float | None = None, **extra: Any) -> dict[str, Any]:
    """A ``lensd.power/1`` body; ``total_w`` defaults to the sum of the tracks."""
    t = {str(k): float(v) for k, v in tracks.items()}
    body = {"tracks": t, "total_w": float(sum(t.values()) if total_w is None else total_w), "source": source, "period_s": float(period_s), **extra}
    _check_body(SCHEMA_POWER, body)
    return body


def map_summary(*, map_id: str, places: int, shape: Sequence[int], source: str, **extra: Any) -> dict[str, Any]:
    """The map summary used in status, map events and the ``map`` query reply.
    ``shape`` is (inputs, features, places); ``source`` the file path, "demo" or "remote"."""
    return to_plain({"map_id": map_id, "places": places, "shape": list(shape), "source": source, **extra})


def status_body(
    *,
    state: str,
    device: Mapping[str, Any],
    map: Mapping[str, Any] | None,
    rates: Mapping[str, float],
    counters: Mapping[str, int],
    last_error: str | None,
    uptime_s: float,
    version: str,
    **extra: Any,
) -> dict[str, Any]:
    """A ``lensd.status/1`` body. ``device`` is {backend, name, detail}."""
    body = {
        "state": state,
        "device": dict(device),
        "map": None if map is None else dict(map),
        "rates": {k: float(v) for k, v in rates.items()},
        "counters": dict(counters),
        "last_error": last_error,
        "uptime_s": float(uptime_s),
        "version": version,
        **extra,
    }
    _check_body(SCHEMA_STATUS, body)
    return body


def map_event_body(
    *,
    event: str,
    origin: str,
    map_id: str | None = None,
    reason: str | None = None,
    swap_ms: float | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """A ``lensd.map/1`` body: a map was loaded (and swapped in) or rejected."""
    body = {"event": event, "map_id": map_id, "origin": origin, "reason": reason, "swap_ms": None if swap_ms is None else float(swap_ms), **extra}
    _check_body(SCHEMA_MAP, body)
    return body


def teach_body(*, state: str, extend: bool, seconds: float, events: int, **extra: Any) -> dict[str, Any]:
    """A ``lensd.teach/1`` body: the reply of ``map/teach`` (and the ``teach`` field of its
    ``lensd.map/1`` events)."""
    body = {"state": state, "extend": bool(extend), "seconds": float(seconds), "events": int(events),
            **{k: v for k, v in extra.items() if v is not None}}
    _check_body(SCHEMA_TEACH, body)
    return body


def _flatten(values: Any) -> list[Any]:
    out: list[Any] = []
    for v in to_plain(values):
        if isinstance(v, list):
            out.extend(_flatten(v))
        else:
            out.append(v)
    return out


def _check_body(schema: str, body: Mapping[str, Any]) -> None:
    _check_fields(to_plain(body), BODIES[schema])


def is_finite_number(value: Any) -> bool:
    """True for an int or a finite float (not a bool); for renderers."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
