"""The place map file (``.lensmap``): the unit the daemon loads and hot-swaps."""
from __future__ import annotations

import hashlib
import json
import math
import os
import stat
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from typing import Any

import numpy as np

from lensd.core.chip import ChipLayer, ChipNetwork
from lensd.core.frontend import Preprocessing
from lensd.core.models import ChainNetwork, FloatLayer
from lensd.core.network import LensNetwork
from lensd.core.text import bad_text_path
from lensd.errors import DataError


@dataclass(frozen=True)
class Place:
    """One place of the map: one output neuron, one bin of the mapping traverse."""

    index: int
    name: str | None = None
    position: tuple[float, float] | None = None  # (x, y) metres in the map frame, if known


# --------------------------------------------------------------------------------------
# The file format
#
#   offset 0   8 bytes   magic b"LENSMAP\0"
#          8   u16 LE    format version (1)
#         10   u16 LE    flags (0; reserved)
#         12   u32 LE    header length H
#         16   H bytes   UTF-8 JSON header, space padded so that 16 + H is a multiple of 8
#     16 + H   N bytes   payload: raw little-endian arrays, each at an 8-aligned offset
#                        (offsets in the header are relative to the payload start);
#                        N is the header's "payload_nbytes"
#  16 + H + N  32 bytes  sha256 of every byte before it
#
# The header is the whole description; the payload is only bytes. A reader that
# understands the header never needs to guess, and one that does not refuses the file.
# --------------------------------------------------------------------------------------

MAGIC = b"LENSMAP\x00"
FORMAT_VERSION = 1  # what the paper's two-layer STDP maps are written as (unchanged)
CHAIN_FORMAT_VERSION = 2  # any other map kind: a named chain of layers (see _canonical_chain)
SUPPORTED_VERSIONS: frozenset[int] = frozenset({1, 2})
DEFAULT_MAX_BYTES = 64 * 2**20
NEURON = "iaf"

_PREAMBLE = struct.Struct("<8sHHI")
_HASH_BYTES = 32
_ALIGN = 8
_INT8 = (-128, 127)
_INT16 = (-32768, 32767)

_F4, _I1, _I2 = "<f4", "|i1", "<i2"
# name -> (dtype code, shape as a function of (inputs, features, places))
_FIXED_ARRAYS: dict[str, tuple[str, Callable[[int, int, int], tuple[int, ...]]]] = {
    "network/w_feat": (_F4, lambda i, f, p: (f, i)),
    "network/w_out": (_F4, lambda i, f, p: (p, f)),
    "network/thr_feat": (_F4, lambda i, f, p: (f,)),
    "network/thr_out": (_F4, lambda i, f, p: (p,)),
    "chip/w_feat": (_I1, lambda i, f, p: (f, i)),
    "chip/w_out": (_I1, lambda i, f, p: (p, f)),
    "chip/thr_feat": (_I2, lambda i, f, p: (f,)),
    "chip/thr_out": (_I2, lambda i, f, p: (p,)),
}
_CALIBRATION_PREFIX = "calibration/"
_HEADER_KEYS = frozenset(
    {
        "format_version", "architecture", "network", "chip", "preprocessing", "places",
        "matching", "training", "calibration", "source", "created", "payload_nbytes", "arrays",
    }
)
_CHIP_INTS = ("vmin_feat", "vmin_out", "leak_feat", "leak_out")
_CHIP_FLOATS = ("scale_feat", "scale_out")


class MapError(DataError):
    """A place map that cannot be trusted: unreadable, inconsistent or unsupported.

    The daemon hot-swaps maps from a watched directory, so a bad file must cost one log
    line, never a crash: every way a file can be wrong surfaces as this one type, with a
    message that says what was wrong.
    """


def _utc_now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclass(eq=False)
class PlaceMap:
    """Everything the daemon needs to recognise places on one route.

    Float network (for the software path and for re-quantising), the chip network it was
    quantised to, how events become inputs, one :class:`Place` per output neuron, and the
    matcher's settings and calibration. ``eq`` is identity because the fields hold arrays;
    compare :attr:`map_id` for equal content.
    """

    network: LensNetwork | ChainNetwork
    chip: ChipNetwork
    preprocessing: Preprocessing
    places: list[Place]
    matching: dict[str, Any] = field(default_factory=dict)
    calibration: dict[str, np.ndarray] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    created: str = field(default_factory=_utc_now)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(inputs, features, places); for a chain map, features = the place layer's inputs."""
        return self.network.shape

    @property
    def kind(self) -> str:
        """The map kind: ``stdp`` (the paper's network) or a chain kind (:mod:`lensd.core.models`)."""
        return self.network.kind if isinstance(self.network, ChainNetwork) else "stdp"

    @property
    def sequence_length(self) -> int:
        """The matcher sequence length the map stores, else the one default
        (:data:`lensd.core.matching.DEFAULT_SEQUENCE_LENGTH`). MapError for a bad one."""
        from lensd.core.matching import stored_sequence_length

        try:
            return stored_sequence_length(self.matching)
        except ValueError as e:
            raise MapError(str(e)) from None

    @property
    def map_id(self) -> str:
        """First 16 hex digits of the file's content hash.

        Recomputed from the canonical serialisation on every call (the dataclass is
        mutable), so it always names the content as it is now. Raises MapError if the
        map is not valid.
        """
        return dumps(self)[-_HASH_BYTES:].hex()[:16]


# ----- checking the object (shared by dumps and loads) ---------------------------------


def _float32(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise MapError(f"{name} must be a numpy array, got {type(value).__name__}")
    if value.dtype.kind not in "fiu":
        raise MapError(f"{name} must be a float array, got dtype {value.dtype}")
    if value.shape != shape:
        raise MapError(f"{name}: expected shape {shape}, got {value.shape}")
    with np.errstate(over="ignore"):
        out = np.ascontiguousarray(value, dtype="<f4")
    if not np.isfinite(out).all():
        raise MapError(f"{name} contains NaN or infinite values (or overflows float32)")
    return out


def _integers(name: str, value: object, shape: tuple[int, ...], dtype: str) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise MapError(f"{name} must be a numpy array, got {type(value).__name__}")
    if value.dtype.kind not in "iu":
        raise MapError(f"{name} must be an integer array ({np.dtype(dtype)}), got dtype {value.dtype}")
    if value.shape != shape:
        raise MapError(f"{name}: expected shape {shape}, got {value.shape}")
    lo, hi = _INT8 if dtype == _I1 else _INT16
    if value.size and (int(value.min()) < lo or int(value.max()) > hi):
        raise MapError(
            f"{name} values out of {np.dtype(dtype)} range [{lo}, {hi}]: "
            f"min {int(value.min())}, max {int(value.max())}"
        )
    return np.ascontiguousarray(value, dtype=dtype)


def _int_scalar(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise MapError(f"{name} must be an integer, got {type(value).__name__}")
    v = int(value)
    if not lo <= v <= hi:
        raise MapError(f"{name} = {v} is out of range [{lo}, {hi}]")
    return v


def _float_scalar(name: str, value: object, *, positive: bool = False) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise MapError(f"{name} must be a number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise MapError(f"{name} must be finite, got {v}")
    if positive and v <= 0:
        raise MapError(f"{name} must be > 0, got {v}")
    return v


def _int_pair(name: str, value: object, lo: int = 0) -> tuple[int, int]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise MapError(f"{name} must be a pair of integers, got {value!r:.80}")
    return (_int_scalar(f"{name}[0]", value[0], lo, 2**31 - 1), _int_scalar(f"{name}[1]", value[1], lo, 2**31 - 1))


def _check_preprocessing(p: object, inputs: int) -> Preprocessing:
    """Normalise and check ``p``; the selected grid must produce exactly ``inputs`` inputs."""
    if not isinstance(p, Preprocessing):
        raise MapError(f"preprocessing must be a Preprocessing, got {type(p).__name__}")
    sensor = _int_pair("preprocessing.sensor_size", p.sensor_size, lo=1)
    origin = _int_pair("preprocessing.roi_origin", p.roi_origin)
    cut = _int_pair("preprocessing.roi_cut", p.roi_cut)
    stride = _int_scalar("preprocessing.stride", p.stride, 1, 2**31 - 1)
    pixel = _int_pair("preprocessing.pixel", p.pixel)
    bin_us = _int_scalar("preprocessing.bin_us", p.bin_us, 1, 2**63 - 1)
    hot = None if p.hot_pixel_hz is None else _float_scalar("preprocessing.hot_pixel_hz", p.hot_pixel_hz, positive=True)
    for axis in (0, 1):
        if not origin[axis] <= cut[axis] < sensor[axis]:
            raise MapError(
                f"preprocessing: region of interest {origin}..{cut} (inclusive) does not fit "
                f"the {sensor[0]}x{sensor[1]} sensor"
            )
        if pixel[axis] >= stride:
            raise MapError(f"preprocessing.pixel {pixel} is outside the {stride}x{stride} stride block")
    q = Preprocessing(sensor, origin, cut, stride, pixel, bin_us, hot)
    w, h = q.input_shape
    if w * h != inputs:
        raise MapError(
            f"inconsistent architecture: preprocessing selects a {w}x{h} grid ({w * h} inputs) "
            f"but the network has {inputs} inputs"
        )
    return q


def _check_places(places: object, n: int) -> list[Place]:
    if not isinstance(places, list):
        raise MapError(f"places must be a list, got {type(places).__name__}")
    if len(places) != n:
        raise MapError(f"inconsistent architecture: {len(places)} places listed but the network has {n} place neurons")
    out = []
    for i, pl in enumerate(places):
        if not isinstance(pl, Place):
            raise MapError(f"places[{i}] must be a Place, got {type(pl).__name__}")
        if isinstance(pl.index, bool) or not isinstance(pl.index, (int, np.integer)) or int(pl.index) != i:
            raise MapError(f"place indices must be 0..{n - 1} in order: places[{i}] has index {pl.index!r}")
        if pl.name is not None and not isinstance(pl.name, str):
            raise MapError(f"places[{i}].name must be a string or None, got {type(pl.name).__name__}")
        pos = pl.position
        if pos is not None:
            if not isinstance(pos, (tuple, list)) or len(pos) != 2:
                raise MapError(f"places[{i}].position must be an (x, y) pair, got {pos!r:.80}")
            pos = (_float_scalar(f"places[{i}].position[0]", pos[0]), _float_scalar(f"places[{i}].position[1]", pos[1]))
        out.append(Place(i, pl.name, pos))
    return out


def _json_value(name: str, value: object) -> Any:
    """``value`` as plain JSON data (numpy scalars unwrapped), or MapError."""

    def unwrap(o: object) -> object:
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError(f"{type(o).__name__} is not JSON serialisable")

    try:
        return json.loads(json.dumps(value, allow_nan=False, default=unwrap, sort_keys=True))
    except (TypeError, ValueError, RecursionError) as e:
        raise MapError(f"{name} must be JSON-serialisable without NaN/inf: {e}") from None


def _check_created(value: object) -> str:
    if not isinstance(value, str):
        raise MapError(f"created must be a string, got {type(value).__name__}")
    try:
        datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        raise MapError(f"created is not an ISO 8601 timestamp: {value!r:.80}") from None
    return value


def _canonical(m: PlaceMap) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Check ``m`` and return its header fields (minus the array table) and its arrays.

    This is the single definition of a valid map: dumps refuses to write what this
    rejects, and loads runs it on what it read.
    """
    if not isinstance(m, PlaceMap):
        raise MapError(f"expected a PlaceMap, got {type(m).__name__}")
    if isinstance(m.network, ChainNetwork):
        return _canonical_chain(m)
    net, chip = m.network, m.chip
    if not isinstance(net, LensNetwork):
        raise MapError(f"network must be a LensNetwork, got {type(net).__name__}")
    if not isinstance(chip, ChipNetwork):
        raise MapError(f"chip must be a ChipNetwork, got {type(chip).__name__}")
    for attr, axes in (("w_feat", "(features, inputs)"), ("w_out", "(places, features)")):
        w = getattr(net, attr)
        if not isinstance(w, np.ndarray) or w.ndim != 2 or 0 in w.shape:
            got = w.shape if isinstance(w, np.ndarray) else type(w).__name__
            raise MapError(f"network.{attr} must be a non-empty 2-D {axes} array, got {got}")
    feats, inputs = net.w_feat.shape
    places = net.w_out.shape[0]
    if net.w_out.shape[1] != feats:
        raise MapError(
            f"inconsistent architecture: network.w_out has {net.w_out.shape[1]} columns "
            f"but network.w_feat has {feats} rows (features)"
        )
    arrays: dict[str, np.ndarray] = {}
    for part, obj in (("network", net), ("chip", chip)):
        for attr in ("w_feat", "w_out", "thr_feat", "thr_out"):
            name = f"{part}/{attr}"
            dtype, shape_of = _FIXED_ARRAYS[name]
            shape = shape_of(inputs, feats, places)
            value = getattr(obj, attr)
            if isinstance(value, np.ndarray) and value.shape != shape:
                raise MapError(
                    f"inconsistent architecture: {part}.{attr} has shape {value.shape} but "
                    f"(inputs, features, places) = {(inputs, feats, places)} needs {shape}"
                )
            label = f"{part}.{attr}"
            arrays[name] = _float32(label, value, shape) if dtype == _F4 else _integers(label, value, shape, dtype)
    if not isinstance(m.calibration, dict):
        raise MapError(f"calibration must be a dict, got {type(m.calibration).__name__}")
    for key in sorted(m.calibration, key=str):
        if not isinstance(key, str) or not key:
            raise MapError(f"calibration names must be non-empty strings, got {key!r:.80}")
        arrays[_CALIBRATION_PREFIX + key] = _float32(f"calibration[{key!r}]", m.calibration[key], (places,))
    chip_scalars: dict[str, Any] = {}
    for attr in _CHIP_INTS:
        lo = 0 if attr.startswith("leak") else _INT16[0]
        chip_scalars[attr] = _int_scalar(f"chip.{attr}", getattr(chip, attr), lo, _INT16[1])
    for attr in _CHIP_FLOATS:
        chip_scalars[attr] = _float_scalar(f"chip.{attr}", getattr(chip, attr), positive=True)
    pre = _check_preprocessing(m.preprocessing, inputs)
    place_list = _check_places(m.places, places)
    if not isinstance(m.source, str):
        raise MapError(f"source must be a string, got {type(m.source).__name__}")
    for name in ("matching", "training"):
        if not isinstance(getattr(m, name), dict):
            raise MapError(f"{name} must be a dict, got {type(getattr(m, name)).__name__}")
    header = {
        "format_version": FORMAT_VERSION,
        "architecture": {"inputs": inputs, "features": feats, "places": places, "neuron": NEURON},
        "network": {"input_scale": _float_scalar("network.input_scale", net.input_scale, positive=True)},
        "chip": chip_scalars,
        "preprocessing": {
            "sensor_size": list(pre.sensor_size),
            "roi_origin": list(pre.roi_origin),
            "roi_cut": list(pre.roi_cut),
            "stride": pre.stride,
            "pixel": list(pre.pixel),
            "bin_us": pre.bin_us,
            "hot_pixel_hz": pre.hot_pixel_hz,
        },
        "places": [_place_json(p) for p in place_list],
        "matching": _json_value("matching", m.matching),
        "training": _json_value("training", m.training),
        "calibration": sorted(m.calibration),
        "source": m.source,
        "created": _check_created(m.created),
    }
    _check_text(header)
    return header, arrays


def _place_json(p: Place) -> dict[str, Any]:
    d: dict[str, Any] = {"index": p.index}
    if p.name is not None:
        d["name"] = p.name
    if p.position is not None:
        d["position"] = list(p.position)
    return d


def validate(m: PlaceMap) -> None:
    """Raise MapError unless ``m`` would survive a save/load round trip unchanged."""
    _canonical(m)


# ----- writing ------------------------------------------------------------------------


def _align(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def _header_bytes(header: dict[str, Any]) -> bytes:
    """Canonical JSON (sorted keys, no NaN, ASCII), space padded so the payload is aligned."""
    text = json.dumps(header, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    raw = text.encode("ascii")
    return raw + b" " * (_align(_PREAMBLE.size + len(raw)) - _PREAMBLE.size - len(raw))


def dumps(m: PlaceMap) -> bytes:
    """Serialise ``m``; the same content always gives the same bytes (and map_id)."""
    header, arrays = _canonical(m)
    table: dict[str, Any] = {}
    chunks: list[bytes] = []
    offset = 0
    for name, arr in arrays.items():
        raw = arr.tobytes()
        table[name] = {"dtype": arr.dtype.str, "shape": list(arr.shape), "offset": offset, "nbytes": len(raw)}
        padded = _align(len(raw))
        chunks.append(raw + b"\x00" * (padded - len(raw)))
        offset += padded
    header["arrays"] = table
    header["payload_nbytes"] = offset
    hb = _header_bytes(header)
    body = _PREAMBLE.pack(MAGIC, header["format_version"], 0, len(hb)) + hb + b"".join(chunks)
    return body + hashlib.sha256(body).digest()


def save(m: PlaceMap, path: str | os.PathLike[str]) -> None:
    """Write ``m`` to ``path`` atomically.

    The daemon watches its map directory: the bytes go to a hidden temporary file in the
    same directory (same filesystem, so the rename is atomic), are fsynced, and only then
    renamed over ``path``. A reader sees the old file or the new one, never half of one,
    and a crash leaves at worst a stray ``.*.tmp``.
    """
    from lensd.io.fileio import atomic_write

    atomic_write(path, dumps(m))  # dumps refuses an invalid map before the disk is touched


# ----- reading ------------------------------------------------------------------------


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text[:40]} overflows to infinity")
    return v


def _no_constants(text: str) -> float:
    raise ValueError(f"{text} is not allowed")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for k, v in pairs:
        if k in d:
            raise ValueError(f"duplicate key {k!r:.60}")
        d[k] = v
    return d


def _check_text(header: Any) -> None:
    """Every string of a map (names, metadata, calibration names) is valid UTF-8: a lone
    surrogate (JSON ``"\\ud800"``) would pass as a ``str`` and fail when published."""
    where = bad_text_path(header)
    if where is not None:
        raise MapError(f"{where} is not valid UTF-8 text (it holds a lone surrogate)")


def _parse_json(raw: bytes) -> Any:
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise MapError(f"header is not valid UTF-8: {e}") from None
    try:
        obj = json.loads(
            text, parse_float=_finite_float, parse_constant=_no_constants, object_pairs_hook=_unique_keys
        )
        _check_text(obj)
        return obj
    except RecursionError:
        raise MapError("header is not valid JSON: nested too deeply") from None
    except ValueError as e:
        raise MapError(f"header is not valid JSON: {e}") from None


_KINDS: dict[str, tuple[type, ...]] = {
    "int": (int,), "number": (int, float), "str": (str,), "dict": (dict,), "list": (list,),
}


def _get(d: dict[str, Any], key: str, kind: str, where: str, *, optional: bool = False) -> Any:
    """``d[key]`` checked to be of JSON ``kind``; MapError naming ``where.key`` otherwise."""
    label = f"{where}.{key}" if where else key
    if key not in d:
        if optional:
            return None
        raise MapError(f"header: missing key '{label}'")
    v = d[key]
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, _KINDS[kind]):
        raise MapError(f"header: key '{label}' must be of type {kind}, got {type(v).__name__}")
    if kind == "number" and not _is_number(v):
        raise MapError(f"header: key '{label}' is beyond the range of a float")
    return v


def _is_number(v: Any) -> bool:
    """A JSON number that converts to a float (JSON integers have no size limit)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    return not isinstance(v, int) or -(2**1023) < v < 2**1023


def _only(d: dict[str, Any], allowed: Iterable[str], where: str) -> None:
    extra = sorted(set(d) - set(allowed))
    if extra:
        raise MapError(f"header: unknown key '{where + '.' if where else ''}{extra[0]}'")


def _section(header: dict[str, Any], key: str, allowed: Iterable[str]) -> dict[str, Any]:
    d = _get(header, key, "dict", "")
    _only(d, allowed, key)
    return d


def _read_arrays(
    header: dict[str, Any], payload: memoryview, dims: tuple[int, int, int], calibration: list[str]
) -> dict[str, np.ndarray]:
    expected: dict[str, tuple[str, tuple[int, ...]]] = {
        name: (dtype, shape_of(*dims)) for name, (dtype, shape_of) in _FIXED_ARRAYS.items()
    }
    for cname in calibration:
        expected[_CALIBRATION_PREFIX + cname] = (_F4, (dims[2],))
    return _read_table(header, payload, expected, needs=f" but (inputs, features, places) = {dims} needs")


def _from_header(header: Any, payload: memoryview) -> PlaceMap:
    if not isinstance(header, dict):
        raise MapError(f"header must be a JSON object, got {type(header).__name__}")
    _only(header, _HEADER_KEYS, "")
    version = _get(header, "format_version", "int", "")
    if version != FORMAT_VERSION:
        raise MapError(f"header format_version {version} disagrees with the preamble's {FORMAT_VERSION}")
    arch = _section(header, "architecture", ("inputs", "features", "places", "neuron"))
    dims = tuple(_get(arch, k, "int", "architecture") for k in ("inputs", "features", "places"))
    for k, v in zip(("inputs", "features", "places"), dims):
        if v < 1:
            raise MapError(f"header: architecture.{k} must be >= 1, got {v}")
    neuron = _get(arch, "neuron", "str", "architecture")
    if neuron != NEURON:
        raise MapError(f"unsupported neuron model {neuron!r:.40} (supported: {NEURON!r})")
    calibration = _get(header, "calibration", "list", "")
    for c in calibration:
        if not isinstance(c, str) or not c:
            raise MapError(f"header: calibration names must be non-empty strings, got {c!r:.80}")
    if len(set(calibration)) != len(calibration):
        raise MapError("header: duplicate calibration name")
    arrays = _read_arrays(header, payload, dims, calibration)  # type: ignore[arg-type]

    net_h = _section(header, "network", ("input_scale",))
    chip_h = _section(header, "chip", _CHIP_INTS + _CHIP_FLOATS)
    pre_h = _section(
        header, "preprocessing",
        ("sensor_size", "roi_origin", "roi_cut", "stride", "pixel", "bin_us", "hot_pixel_hz"),
    )
    pre = Preprocessing(
        sensor_size=_pair(pre_h, "sensor_size"),
        roi_origin=_pair(pre_h, "roi_origin"),
        roi_cut=_pair(pre_h, "roi_cut"),
        stride=_get(pre_h, "stride", "int", "preprocessing"),
        pixel=_pair(pre_h, "pixel"),
        bin_us=_get(pre_h, "bin_us", "int", "preprocessing"),
        hot_pixel_hz=_get(pre_h, "hot_pixel_hz", "number", "preprocessing", optional=True),
    )
    places = _places_from_header(header)
    m = PlaceMap(
        network=LensNetwork(
            arrays["network/w_feat"], arrays["network/w_out"], arrays["network/thr_feat"], arrays["network/thr_out"],
            input_scale=_get(net_h, "input_scale", "number", "network"),
        ),
        chip=ChipNetwork(
            arrays["chip/w_feat"], arrays["chip/w_out"], arrays["chip/thr_feat"], arrays["chip/thr_out"],
            **{k: _get(chip_h, k, "int", "chip") for k in _CHIP_INTS},
            **{k: float(_get(chip_h, k, "number", "chip")) for k in _CHIP_FLOATS},
        ),
        preprocessing=pre,
        places=places,
        matching=_get(header, "matching", "dict", ""),
        calibration={c: arrays[_CALIBRATION_PREFIX + c] for c in calibration},
        training=_get(header, "training", "dict", ""),
        source=_get(header, "source", "str", ""),
        created=_get(header, "created", "str", ""),
    )
    _canonical(m)  # finiteness, ranges, preprocessing/place consistency
    m.network.input_scale = float(m.network.input_scale)
    if m.preprocessing.hot_pixel_hz is not None:
        m.preprocessing = replace(m.preprocessing, hot_pixel_hz=float(m.preprocessing.hot_pixel_hz))
    return m


def _pair(d: dict[str, Any], key: str) -> tuple[int, int]:
    v = _get(d, key, "list", "preprocessing")
    if len(v) != 2 or any(isinstance(x, bool) or not isinstance(x, int) for x in v):
        raise MapError(f"header: preprocessing.{key} must be a pair of integers, got {v!r:.80}")
    return (v[0], v[1])


def loads(data: bytes, *, max_bytes: int = DEFAULT_MAX_BYTES) -> PlaceMap:
    """Parse and fully check a map file's bytes. Raises only MapError."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MapError(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    n = len(data)
    if n > max_bytes:
        raise MapError(f"file is {n} bytes, over the size limit of {max_bytes} bytes")
    head = data[: len(MAGIC)]
    if head != MAGIC[: len(head)]:
        raise MapError(f"bad magic {head!r}: not a place map (expected {MAGIC!r})")
    if n < _PREAMBLE.size:
        raise MapError(f"truncated: expected at least {_PREAMBLE.size} bytes of preamble, got {n}")
    _, version, flags, header_len = _PREAMBLE.unpack_from(data)
    if version not in SUPPORTED_VERSIONS:
        raise MapError(
            f"unsupported format version {version} (this reader supports {sorted(SUPPORTED_VERSIONS)})"
        )
    if flags != 0:
        raise MapError(f"unsupported flags 0x{flags:04x} (format version {version} defines none)")
    header_end = _PREAMBLE.size + header_len
    if n < header_end + _HASH_BYTES:
        raise MapError(
            f"truncated: expected at least {header_end + _HASH_BYTES} bytes "
            f"(header of {header_len} bytes plus hash), got {n}"
        )
    header = _parse_json(data[_PREAMBLE.size : header_end])
    if not isinstance(header, dict):
        raise MapError(f"header must be a JSON object, got {type(header).__name__}")
    payload_nbytes = _get(header, "payload_nbytes", "int", "")
    if payload_nbytes < 0:
        raise MapError(f"header: payload_nbytes must be >= 0, got {payload_nbytes}")
    total = header_end + payload_nbytes + _HASH_BYTES
    if n < total:
        raise MapError(f"truncated: expected {total} bytes, got {n}")
    if n > total:
        raise MapError(f"{n - total} unexpected trailing bytes: expected {total} bytes, got {n}")
    digest = hashlib.sha256(memoryview(data)[: n - _HASH_BYTES]).digest()
    if digest != data[n - _HASH_BYTES :]:
        raise MapError(
            f"hash mismatch: content sha256 {digest.hex()[:16]}... but the file records "
            f"{data[n - _HASH_BYTES:].hex()[:16]}... (corrupted)"
        )
    payload = memoryview(data)[header_end : header_end + payload_nbytes]
    if version == CHAIN_FORMAT_VERSION:
        return _from_header_chain(header, payload)
    return _from_header(header, payload)


def read_bytes(path: str | os.PathLike[str], max_bytes: int = DEFAULT_MAX_BYTES) -> bytes:
    """The bytes of a map file: a regular file (symlinks followed) of at most ``max_bytes``.

    Opened non-blocking, so a FIFO named ``*.lensmap`` is refused at once instead of
    stalling the daemon's loader; the type is checked on the open descriptor, and at most
    ``max_bytes + 1`` bytes are ever read, so ``/dev/zero`` behind a symlink costs nothing.
    Every failure is a MapError naming the path.
    """
    name = os.fspath(path)
    try:
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except (OSError, ValueError) as e:  # ValueError: e.g. a NUL byte in the path
        raise MapError(f"{name}: cannot open: {getattr(e, 'strerror', None) or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise MapError(f"{name}: not a regular file")
        if st.st_size > max_bytes:
            raise MapError(f"{name}: file is {st.st_size} bytes, over the size limit of {max_bytes} bytes")
        chunks, got = [], 0
        while got <= max_bytes:
            b = os.read(fd, min(1 << 20, max_bytes + 1 - got))
            if not b:
                break
            chunks.append(b)
            got += len(b)
        if got > max_bytes:
            raise MapError(f"{name}: grew past the size limit of {max_bytes} bytes while being read")
        return b"".join(chunks)
    except OSError as e:
        raise MapError(f"{name}: cannot read: {e.strerror or e}") from None
    finally:
        os.close(fd)


def load(path: str | os.PathLike[str], *, max_bytes: int = DEFAULT_MAX_BYTES) -> PlaceMap:
    """Read and check the map at ``path``; every failure is a MapError naming the path."""
    name = os.fspath(path)
    data = read_bytes(name, max_bytes)
    try:
        return loads(data, max_bytes=max_bytes)
    except MapError as e:
        msg = str(e)
        raise MapError(msg if msg.startswith(f"{name}: ") else f"{name}: {msg}") from None


def summary(m: PlaceMap) -> dict[str, Any]:
    """JSON-serialisable description of ``m`` for the daemon's status and ``lensd map info``."""
    header, _ = _canonical(m)
    inputs, features, places = m.shape
    return {
        "map_id": m.map_id,
        "format_version": header["format_version"],
        "kind": m.kind,
        "layers": [[l.name, int(l.w.shape[1]), int(l.w.shape[0])] for l in m.chip.layers],
        "shape": [inputs, features, places],  # (inputs, features, places), as PlaceMap.shape
        "neuron": NEURON,
        "places": places,
        "named_places": sum(p.name is not None for p in m.places),
        "places_with_position": sum(p.position is not None for p in m.places),
        "source": m.source,
        "created": m.created,
        "preprocessing": header["preprocessing"],
        "matching": header["matching"],
        "training": header["training"],
        "calibration": header["calibration"],
    }


# ----- format version 2: a chain of named layers (every map kind but the paper's) -----------------
#
# Same container as version 1 (preamble, JSON header, aligned payload, sha256). The header
# differs in three keys: "kind" (the map kind), "architecture.layers" (the chain, input side
# first, place layer last: name, inputs, outputs, and the chip layer's vmin, leak, scale) and
# "cores" (layer name -> Speck2f core from the fit check, {} when it does not fit; a split place
# layer adds NAME#j for its further parts and relay#j for its relays). Arrays are
# "network/<layer>/w" f4 (out, in), "network/<layer>/thr" f4 (out,), "chip/<layer>/w" i1,
# "chip/<layer>/thr" i2, and the calibration arrays as in version 1.

_CHAIN_HEADER_KEYS = frozenset(
    {
        "format_version", "kind", "architecture", "network", "cores", "preprocessing", "places",
        "matching", "training", "calibration", "source", "created", "payload_nbytes", "arrays",
    }
)
_LAYER_KEYS = ("name", "inputs", "outputs", "vmin", "leak", "scale")
_MAX_LAYERS = 8


def _layer_name(name: object, where: str) -> str:
    if not isinstance(name, str) or not 1 <= len(name) <= 32 or not all(ch.isalnum() or ch == "_" for ch in name):
        raise MapError(f"{where}: layer names must be 1-32 letters, digits or '_', got {name!r:.40}")
    if name == "selection":
        raise MapError(f"{where}: 'selection' is the front end's layer name, not a network layer's")
    return name


def _pre_json(pre: Preprocessing) -> dict[str, Any]:
    return {
        "sensor_size": list(pre.sensor_size), "roi_origin": list(pre.roi_origin), "roi_cut": list(pre.roi_cut),
        "stride": pre.stride, "pixel": list(pre.pixel), "bin_us": pre.bin_us, "hot_pixel_hz": pre.hot_pixel_hz,
    }


def _canonical_chain(m: PlaceMap) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    from lensd.core.chip import check_chip_fit
    from lensd.core.models import KINDS

    net, chip = m.network, m.chip
    if not isinstance(chip, ChipNetwork):
        raise MapError(f"chip must be a ChipNetwork, got {type(chip).__name__}")
    if net.kind not in KINDS or net.kind == "stdp":
        raise MapError(f"unknown chain map kind {net.kind!r:.40} (known: {[k for k in KINDS if k != 'stdp']})")
    fl, cl = list(net.layers), list(chip.layers)
    if not 1 <= len(fl) <= _MAX_LAYERS:
        raise MapError(f"a chain map has 1..{_MAX_LAYERS} layers, got {len(fl)}")
    if len(fl) != len(cl):
        raise MapError(f"inconsistent architecture: {len(fl)} float layers but {len(cl)} chip layers")
    arrays: dict[str, np.ndarray] = {}
    layers_h = []
    names = set()
    n_in = None
    for j, (f, c) in enumerate(zip(fl, cl)):
        if not isinstance(f, FloatLayer) or not isinstance(c, ChipLayer):
            raise MapError(f"layer {j} must be a FloatLayer and a ChipLayer")
        name = _layer_name(f.name, f"layer {j}")
        if c.name != name:
            raise MapError(f"layer {j}: float layer '{name}' but chip layer {c.name!r:.40}")
        if name in names:
            raise MapError(f"duplicate layer name '{name}'")
        names.add(name)
        w = f.w
        if not isinstance(w, np.ndarray) or w.ndim != 2 or 0 in w.shape:
            raise MapError(f"layer '{name}': weights must be a non-empty 2-D (out, in) array")
        out_n, in_n = (int(x) for x in w.shape)
        if n_in is not None and in_n != n_in:
            raise MapError(f"inconsistent architecture: layer '{name}' takes {in_n} inputs, the layer before gives {n_in}")
        n_in = out_n
        arrays[f"network/{name}/w"] = _float32(f"network.{name}.w", w, (out_n, in_n))
        arrays[f"network/{name}/thr"] = _float32(f"network.{name}.thr", f.thr, (out_n,))
        arrays[f"chip/{name}/w"] = _integers(f"chip.{name}.w", c.w, (out_n, in_n), _I1)
        arrays[f"chip/{name}/thr"] = _integers(f"chip.{name}.thr", c.thr, (out_n,), _I2)
        layers_h.append({
            "name": name, "inputs": in_n, "outputs": out_n,
            "vmin": _int_scalar(f"chip.{name}.vmin", c.vmin, _INT16[0], _INT16[1]),
            "leak": _int_scalar(f"chip.{name}.leak", c.leak, 0, _INT16[1]),
            "scale": _float_scalar(f"chip.{name}.scale", c.scale, positive=True),
        })
    inputs, places = layers_h[0]["inputs"], layers_h[-1]["outputs"]
    if not isinstance(m.calibration, dict):
        raise MapError(f"calibration must be a dict, got {type(m.calibration).__name__}")
    for key in sorted(m.calibration, key=str):
        if not isinstance(key, str) or not key:
            raise MapError(f"calibration names must be non-empty strings, got {key!r:.80}")
        arrays[_CALIBRATION_PREFIX + key] = _float32(f"calibration[{key!r}]", m.calibration[key], (places,))
    pre = _check_preprocessing(m.preprocessing, inputs)
    place_list = _check_places(m.places, places)
    if not isinstance(m.source, str):
        raise MapError(f"source must be a string, got {type(m.source).__name__}")
    for name in ("matching", "training"):
        if not isinstance(getattr(m, name), dict):
            raise MapError(f"{name} must be a dict, got {type(getattr(m, name)).__name__}")
    fit = check_chip_fit(chip, pre)
    header = {
        "format_version": CHAIN_FORMAT_VERSION,
        "kind": net.kind,
        "architecture": {"inputs": inputs, "places": places, "neuron": NEURON, "layers": layers_h},
        "network": {"input_scale": _float_scalar("network.input_scale", net.input_scale, positive=True),
                    "params": _json_value("network.params", net.params)},
        "cores": dict(sorted(fit.core_table().items())) if fit.fits else {},
        "preprocessing": _pre_json(pre),
        "places": [_place_json(p) for p in place_list],
        "matching": _json_value("matching", m.matching),
        "training": _json_value("training", m.training),
        "calibration": sorted(m.calibration),
        "source": m.source,
        "created": _check_created(m.created),
    }
    _check_text(header)
    return header, arrays


def _from_header_chain(header: Any, payload: memoryview) -> PlaceMap:
    if not isinstance(header, dict):
        raise MapError(f"header must be a JSON object, got {type(header).__name__}")
    _only(header, _CHAIN_HEADER_KEYS, "")
    version = _get(header, "format_version", "int", "")
    if version != CHAIN_FORMAT_VERSION:
        raise MapError(f"header format_version {version} disagrees with the preamble's {CHAIN_FORMAT_VERSION}")
    kind = _get(header, "kind", "str", "")
    arch = _section(header, "architecture", ("inputs", "places", "neuron", "layers"))
    neuron = _get(arch, "neuron", "str", "architecture")
    if neuron != NEURON:
        raise MapError(f"unsupported neuron model {neuron!r:.40} (supported: {NEURON!r})")
    layers_h = _get(arch, "layers", "list", "architecture")
    if not 1 <= len(layers_h) <= _MAX_LAYERS:
        raise MapError(f"header: architecture.layers must list 1..{_MAX_LAYERS} layers, got {len(layers_h)}")
    calibration = _get(header, "calibration", "list", "")
    for c in calibration:
        if not isinstance(c, str) or not c:
            raise MapError(f"header: calibration names must be non-empty strings, got {c!r:.80}")
    if len(set(calibration)) != len(calibration):
        raise MapError("header: duplicate calibration name")
    specs = []
    for j, lh in enumerate(layers_h):
        where = f"architecture.layers[{j}]"
        if not isinstance(lh, dict):
            raise MapError(f"header: {where} must be of type dict, got {type(lh).__name__}")
        _only(lh, _LAYER_KEYS, where)
        name = _layer_name(_get(lh, "name", "str", where), where)
        n_in, n_out = _get(lh, "inputs", "int", where), _get(lh, "outputs", "int", where)
        if not (1 <= n_in <= 2**20 and 1 <= n_out <= 2**20):
            raise MapError(f"header: {where}: inputs and outputs must be 1..{2**20}, got {n_in}, {n_out}")
        specs.append((name, n_in, n_out, lh))
    places = specs[-1][2]
    if _get(arch, "inputs", "int", "architecture") != specs[0][1] or _get(arch, "places", "int", "architecture") != places:
        raise MapError("inconsistent architecture: architecture.inputs/places disagree with the layer chain")
    expected: dict[str, tuple[str, tuple[int, ...]]] = {}
    for name, n_in, n_out, _ in specs:
        expected[f"network/{name}/w"] = (_F4, (n_out, n_in))
        expected[f"network/{name}/thr"] = (_F4, (n_out,))
        expected[f"chip/{name}/w"] = (_I1, (n_out, n_in))
        expected[f"chip/{name}/thr"] = (_I2, (n_out,))
    for cname in calibration:
        expected[_CALIBRATION_PREFIX + cname] = (_F4, (places,))
    arrays = _read_table(header, payload, expected)
    net_h = _section(header, "network", ("input_scale", "params"))
    params = _get(net_h, "params", "dict", "network")
    fl, cl = [], []
    for name, _, _, lh in specs:
        fl.append(FloatLayer(name, arrays[f"network/{name}/w"], arrays[f"network/{name}/thr"]))
        cl.append(ChipLayer(name, arrays[f"chip/{name}/w"], arrays[f"chip/{name}/thr"],
                            _get(lh, "vmin", "int", "layer"), _get(lh, "leak", "int", "layer"),
                            float(_get(lh, "scale", "number", "layer"))))
    pre_h = _section(header, "preprocessing",
                     ("sensor_size", "roi_origin", "roi_cut", "stride", "pixel", "bin_us", "hot_pixel_hz"))
    pre = Preprocessing(
        sensor_size=_pair(pre_h, "sensor_size"), roi_origin=_pair(pre_h, "roi_origin"), roi_cut=_pair(pre_h, "roi_cut"),
        stride=_get(pre_h, "stride", "int", "preprocessing"), pixel=_pair(pre_h, "pixel"),
        bin_us=_get(pre_h, "bin_us", "int", "preprocessing"),
        hot_pixel_hz=_get(pre_h, "hot_pixel_hz", "number", "preprocessing", optional=True),
    )
    place_list = _places_from_header(header)
    try:
        chip = ChipNetwork.from_layers(cl)
    except ValueError as e:
        raise MapError(f"inconsistent architecture: {e}") from None
    m = PlaceMap(
        network=ChainNetwork(kind, fl, float(_get(net_h, "input_scale", "number", "network")), params),
        chip=chip,
        preprocessing=pre,
        places=place_list,
        matching=_get(header, "matching", "dict", ""),
        calibration={c: arrays[_CALIBRATION_PREFIX + c] for c in calibration},
        training=_get(header, "training", "dict", ""),
        source=_get(header, "source", "str", ""),
        created=_get(header, "created", "str", ""),
    )
    canon, _ = _canonical(m)  # kind, finiteness, ranges, preprocessing/place consistency
    cores = _get(header, "cores", "dict", "")
    if cores != canon["cores"]:
        raise MapError(f"header: cores {cores!r:.120} disagree with the fit check's {canon['cores']!r:.120}")
    if m.preprocessing.hot_pixel_hz is not None:
        m.preprocessing = replace(m.preprocessing, hot_pixel_hz=float(m.preprocessing.hot_pixel_hz))
    return m


def _places_from_header(header: dict[str, Any]) -> list[Place]:
    places = []
    for i, entry in enumerate(_get(header, "places", "list", "")):
        where = f"places[{i}]"
        if not isinstance(entry, dict):
            raise MapError(f"header: {where} must be of type dict, got {type(entry).__name__}")
        _only(entry, ("index", "name", "position"), where)
        pos = _get(entry, "position", "list", where, optional=True)
        numbers = pos is not None and all(_is_number(v) for v in pos)
        if pos is not None and (len(pos) != 2 or not numbers):
            raise MapError(f"header: {where}.position must be a pair of numbers, got {pos!r:.80}")
        places.append(Place(_get(entry, "index", "int", where), _get(entry, "name", "str", where, optional=True),
                            None if pos is None else (float(pos[0]), float(pos[1]))))
    return places


def _read_table(header: dict[str, Any], payload: memoryview, expected: dict[str, tuple[str, tuple[int, ...]]],
                *, needs: str = ", the chain needs"):
    """The arrays the header's table lists, each checked against ``expected`` (name -> dtype,
    shape; ``needs`` says in a shape error what the shape follows from), every byte range
    inside the payload and no two overlapping. Shared by both format versions."""
    table = _get(header, "arrays", "dict", "")
    for name in table:
        if name not in expected:
            raise MapError(f"header: unknown array '{name:.80}' (not in the architecture or calibration list)")
    spans: list[tuple[int, int, str]] = []
    out: dict[str, np.ndarray] = {}
    for name, (dtype, shape) in expected.items():
        if name not in table:
            raise MapError(f"header: missing array '{name}'")
        entry = table[name]
        where = f"arrays.{name}"
        if not isinstance(entry, dict):
            raise MapError(f"header: key '{where}' must be of type dict, got {type(entry).__name__}")
        _only(entry, ("dtype", "shape", "offset", "nbytes"), where)
        if _get(entry, "dtype", "str", where) != dtype:
            raise MapError(f"array '{name}': expected dtype {dtype}, got {entry['dtype']!r:.40}")
        got_shape = _get(entry, "shape", "list", where)
        if got_shape != list(shape) or any(isinstance(d, bool) or not isinstance(d, int) for d in got_shape):
            raise MapError(f"inconsistent architecture: array '{name}' has shape {got_shape!r:.80}{needs} {list(shape)}")
        offset = _get(entry, "offset", "int", where)
        nbytes = _get(entry, "nbytes", "int", where)
        want = math.prod(shape) * np.dtype(dtype).itemsize
        if nbytes != want:
            raise MapError(f"array '{name}': nbytes {nbytes} does not match its dtype and shape ({want})")
        if offset < 0 or offset % _ALIGN:
            raise MapError(f"array '{name}': offset {offset} is not a non-negative multiple of {_ALIGN}")
        if offset + nbytes > len(payload):
            raise MapError(f"array '{name}': bytes {offset}..{offset + nbytes} lie outside the {len(payload)}-byte payload")
        spans.append((offset, offset + nbytes, name))
        out[name] = np.frombuffer(payload, dtype=dtype, count=math.prod(shape), offset=offset).reshape(shape).copy()
    spans.sort()
    for (_, end, a), (start, _, b) in zip(spans, spans[1:]):
        if start < end:
            raise MapError(f"arrays '{a}' and '{b}' overlap in the payload")
    return out
