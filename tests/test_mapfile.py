"""The .lensmap format: round trips, every specific refusal, and fuzzing of the reader.

The helpers here re-implement the container layout from its description (preamble,
padded JSON header, payload, sha256 trailer) rather than calling the writer's internals,
so they double as a check that the format is what the docs say.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import struct
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lensd.core.chip import ChipNetwork
from lensd.io import mapfile as mf
from lensd.io.mapfile import MapError, Place, PlaceMap

PREAMBLE = struct.Struct("<8sHHI")
FUZZ = settings(max_examples=150, deadline=1000, suppress_health_check=[HealthCheck.too_slow])


# ----- helpers ------------------------------------------------------------------------


def split(data: bytes) -> tuple[dict[str, Any], bytes]:
    """(header, payload) of a valid file."""
    _, _, _, hlen = PREAMBLE.unpack_from(data)
    header = json.loads(data[16 : 16 + hlen])
    return header, data[16 + hlen : -32]


def build(
    header: Any = None,
    payload: bytes = b"",
    *,
    raw_header: bytes | None = None,
    version: int = 1,
    flags: int = 0,
    magic: bytes = b"LENSMAP\x00",
) -> bytes:
    """A file around ``header``/``payload`` with a correct hash (so checks past it run)."""
    hb = raw_header if raw_header is not None else json.dumps(header, sort_keys=True).encode()
    hb += b" " * (-(16 + len(hb)) % 8)
    body = PREAMBLE.pack(magic, version, flags, len(hb)) + hb + payload
    return body + hashlib.sha256(body).digest()


def edited(data: bytes, edit) -> bytes:
    """``data`` with its header changed by ``edit(header)`` (in place) and re-hashed."""
    header, payload = split(data)
    edit(header)
    return build(header, payload)


def patch_payload(data: bytes, array: str, index: int, value: bytes) -> bytes:
    header, payload = split(data)
    off = header["arrays"][array]["offset"] + index
    payload = payload[:off] + value + payload[off + len(value) :]
    return build(header, payload)


def refused(data: bytes, *words: str, **kw: Any) -> str:
    with pytest.raises(MapError) as info:
        mf.loads(data, **kw)
    msg = str(info.value)
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


def loads_or_maperror(data: bytes) -> None:
    """The fuzzing contract: a PlaceMap or a MapError, nothing else."""
    try:
        m = mf.loads(data)
    except MapError:
        return
    assert isinstance(m, PlaceMap)


@pytest.fixture(scope="module")
def valid(small_map_factory) -> bytes:
    return mf.dumps(small_map_factory())


# ----- round trip ---------------------------------------------------------------------


def test_round_trip_bit_identical(small_map: PlaceMap) -> None:
    data = mf.dumps(small_map)
    m = mf.loads(data)
    for part in ("network", "chip"):
        for attr in ("w_feat", "w_out", "thr_feat", "thr_out"):
            a, b = getattr(getattr(small_map, part), attr), getattr(getattr(m, part), attr)
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), (part, attr)
    assert m.network.w_feat.dtype == np.float32 and m.chip.w_feat.dtype == np.int8
    assert m.chip.thr_out.dtype == np.int16
    assert m.calibration.keys() == small_map.calibration.keys()
    for k, v in small_map.calibration.items():
        assert m.calibration[k].tobytes() == v.tobytes()
    assert m.network.input_scale == small_map.network.input_scale
    for attr in ("vmin_feat", "vmin_out", "leak_feat", "leak_out", "scale_feat", "scale_out"):
        assert getattr(m.chip, attr) == getattr(small_map.chip, attr)
    assert m.preprocessing == small_map.preprocessing
    assert m.places == small_map.places
    assert (m.matching, m.training, m.source, m.created) == (
        small_map.matching, small_map.training, small_map.source, small_map.created
    )
    assert m.shape == (9, 12, 5)
    assert m.map_id == small_map.map_id == hashlib.sha256(data[:-32]).hexdigest()[:16]
    assert mf.dumps(m) == data  # canonical: re-serialising a loaded map changes nothing


def test_deterministic_and_content_addressed(small_map_factory) -> None:
    a, b = small_map_factory(), small_map_factory()
    assert mf.dumps(a) == mf.dumps(b) and a.map_id == b.map_id
    b.training = {"train_seconds": 1.5, "epochs": 3, "seed": 0}  # same content, other key order
    assert b.map_id == a.map_id
    b.training["epochs"] = 4
    assert b.map_id != a.map_id
    assert len(a.map_id) == 16 and int(a.map_id, 16) >= 0


def test_layout_is_as_documented(small_map: PlaceMap) -> None:
    data = mf.dumps(small_map)
    magic, version, flags, hlen = PREAMBLE.unpack_from(data)
    assert (magic, version, flags) == (b"LENSMAP\x00", mf.FORMAT_VERSION, 0)
    assert (16 + hlen) % 8 == 0
    header, payload = split(data)
    assert len(payload) == header["payload_nbytes"]
    assert header["architecture"] == {"inputs": 9, "features": 12, "places": 5, "neuron": "iaf"}
    for name, entry in header["arrays"].items():
        assert entry["offset"] % 8 == 0
        raw = payload[entry["offset"] : entry["offset"] + entry["nbytes"]]
        arr = np.frombuffer(raw, dtype=entry["dtype"]).reshape(entry["shape"])
        part, attr = name.split("/")
        src = small_map.calibration[attr] if part == "calibration" else getattr(getattr(small_map, part), attr)
        assert arr.tobytes() == src.tobytes()
    assert header["arrays"]["chip/w_feat"]["dtype"] == "|i1"
    assert header["arrays"]["chip/thr_feat"]["dtype"] == "<i2"


def test_defaults_and_minimal_map(small_map: PlaceMap) -> None:
    m = PlaceMap(small_map.network, small_map.chip, small_map.preprocessing, [Place(i) for i in range(5)])
    assert m.matching == {} and m.calibration == {} and m.training == {} and m.source == ""
    assert m.created.endswith("Z")
    back = mf.loads(mf.dumps(m))
    assert back.calibration == {} and back.places == m.places and back.created == m.created


def test_dumps_accepts_wider_dtypes_and_numpy_scalars(small_map: PlaceMap) -> None:
    small_map.network.w_feat = small_map.network.w_feat.astype(np.float64)
    small_map.chip.w_out = small_map.chip.w_out.astype(np.int64)
    small_map.training = {"seed": np.int64(3), "loss": np.float32(0.5)}
    m = mf.loads(mf.dumps(small_map))
    assert m.network.w_feat.dtype == np.float32 and m.chip.w_out.dtype == np.int8
    assert m.training == {"seed": 3, "loss": 0.5}


def test_save_and_load_atomic(tmp_path, small_map: PlaceMap) -> None:
    path = tmp_path / "route.lensmap"
    mf.save(small_map, path)
    assert os.listdir(tmp_path) == ["route.lensmap"]  # no temporary left behind
    assert mf.load(path).map_id == small_map.map_id
    small_map.source = "second"
    mf.save(small_map, str(path))  # replaces in place
    assert mf.load(path).source == "second"
    assert os.listdir(tmp_path) == ["route.lensmap"]


def test_save_invalid_map_leaves_nothing(tmp_path, small_map: PlaceMap) -> None:
    small_map.places = small_map.places[:3]
    with pytest.raises(MapError):
        mf.save(small_map, tmp_path / "bad.lensmap")
    assert os.listdir(tmp_path) == []


def test_summary(small_map: PlaceMap) -> None:
    s = mf.summary(small_map)
    json.dumps(s)  # serialisable
    assert s["map_id"] == small_map.map_id
    assert s["format_version"] == 1
    assert s["shape"] == [9, 12, 5] and s["places"] == 5
    assert s["named_places"] == 3 and s["places_with_position"] == 3
    assert s["source"] == "test" and s["created"] == "2024-01-01T00:00:00Z"
    assert s["matching"] == {"sequence_length": 4, "min_spikes": 1}
    assert s["training"]["epochs"] == 3 and s["preprocessing"]["stride"] == 1
    assert s["calibration"] == ["place_mean", "place_std"]


# ----- container refusals -------------------------------------------------------------


def test_truncated(valid: bytes) -> None:
    refused(valid[:-1], "truncated", f"expected {len(valid)} bytes", f"got {len(valid) - 1}")
    refused(valid[:10], "truncated", "expected at least 16", "got 10")
    refused(valid[:40], "truncated", "got 40")
    refused(b"", "truncated")
    refused(b"LENS", "truncated")


def test_trailing_bytes(valid: bytes) -> None:
    refused(valid + b"\0", "trailing", f"expected {len(valid)}")


def test_bad_magic(valid: bytes) -> None:
    refused(b"PK\x03\x04" + valid[4:], "bad magic")
    refused(b"\x89PNG", "bad magic")


def test_unsupported_version_and_flags(valid: bytes) -> None:
    refused(valid[:8] + struct.pack("<H", 3) + valid[10:], "unsupported format version 3", "[1, 2]")
    header, payload = split(valid)
    refused(build(header, payload, version=2), "unknown key 'chip'")  # a v1 header is no v2 one
    refused(valid[:10] + struct.pack("<H", 1) + valid[12:], "unsupported flags")
    header, payload = split(valid)
    header["format_version"] = 2
    refused(build(header, payload), "format_version 2")


def test_header_not_utf8_or_json(valid: bytes) -> None:
    refused(build(raw_header=b'{"a": "\xff"}'), "not valid UTF-8")
    refused(build(raw_header=b"{not json"), "not valid JSON")
    refused(build(raw_header=b"[1, 2]"), "must be a JSON object")
    refused(build(raw_header=b'{"payload_nbytes": NaN}'), "not valid JSON", "NaN")
    refused(build(raw_header=b'{"payload_nbytes": 1e999}'), "not valid JSON", "infinity")
    refused(build(raw_header=b'{"payload_nbytes": 0, "payload_nbytes": 0}'), "duplicate key")
    refused(build(raw_header=b"[" * 100_000 + b"]" * 100_000), "not valid JSON")


def test_size_limit(valid: bytes, tmp_path) -> None:
    refused(valid, "over the size limit", str(len(valid) - 1), max_bytes=len(valid) - 1)
    assert mf.loads(valid, max_bytes=len(valid)).shape == (9, 12, 5)
    path = tmp_path / "m.lensmap"
    path.write_bytes(valid)
    with pytest.raises(MapError, match="over the size limit") as info:
        mf.load(path, max_bytes=100)
    assert str(path) in str(info.value)
    assert mf.DEFAULT_MAX_BYTES == 64 * 2**20


def test_hash_mismatch(valid: bytes) -> None:
    _, payload = split(valid)
    i = len(valid) - 32 - len(payload) + 3  # a byte inside the payload
    bad = valid[:i] + bytes([valid[i] ^ 1]) + valid[i + 1 :]
    refused(bad, "hash mismatch")
    refused(valid[:-1] + bytes([valid[-1] ^ 0x80]), "hash mismatch")


def test_non_bytes_input() -> None:
    with pytest.raises(MapError, match="expected bytes"):
        mf.loads("LENSMAP")  # type: ignore[arg-type]


# ----- header refusals ----------------------------------------------------------------


def test_missing_keys(valid: bytes) -> None:
    refused(edited(valid, lambda h: h.pop("source")), "missing key 'source'")
    refused(edited(valid, lambda h: h["architecture"].pop("features")), "missing key 'architecture.features'")
    refused(edited(valid, lambda h: h["chip"].pop("scale_out")), "missing key 'chip.scale_out'")
    refused(edited(valid, lambda h: h["preprocessing"].pop("stride")), "missing key 'preprocessing.stride'")
    refused(edited(valid, lambda h: h["arrays"].pop("chip/thr_out")), "missing array 'chip/thr_out'")
    refused(edited(valid, lambda h: h["arrays"]["network/w_feat"].pop("offset")), "'arrays.network/w_feat.offset'")
    refused(edited(valid, lambda h: h["places"][2].pop("index")), "missing key 'places[2].index'")


def test_wrongly_typed_keys(valid: bytes) -> None:
    refused(edited(valid, lambda h: h.update(source=5)), "'source' must be of type str", "int")
    refused(edited(valid, lambda h: h["architecture"].update(places="5")), "'architecture.places'", "int")
    refused(edited(valid, lambda h: h["architecture"].update(inputs=True)), "'architecture.inputs'", "bool")
    refused(edited(valid, lambda h: h.update(matching=[])), "'matching' must be of type dict")
    refused(edited(valid, lambda h: h["network"].update(input_scale="x")), "'network.input_scale'")
    refused(edited(valid, lambda h: h["chip"].update(vmin_feat=1.5)), "'chip.vmin_feat'")
    refused(edited(valid, lambda h: h["preprocessing"].update(pixel=[0])), "preprocessing.pixel")
    refused(edited(valid, lambda h: h["places"][0].update(name=3)), "'places[0].name'")
    refused(edited(valid, lambda h: h["places"][0].update(position=[1, "x"])), "places[0].position")
    refused(edited(valid, lambda h: h.update(places=[1, 2, 3, 4, 5])), "places[0] must be of type dict")
    refused(edited(valid, lambda h: h.update(created="yesterday")), "ISO 8601")


def test_unknown_keys(valid: bytes) -> None:
    refused(edited(valid, lambda h: h.update(bogus=1)), "unknown key 'bogus'")
    refused(edited(valid, lambda h: h["chip"].update(gain=1)), "unknown key 'chip.gain'")
    refused(edited(valid, lambda h: h["arrays"].update({"network/extra": {}})), "unknown array 'network/extra'")


def test_wrong_array_dtype(valid: bytes) -> None:
    def f4_chip(h):
        h["arrays"]["chip/w_feat"]["dtype"] = "<f4"

    refused(edited(valid, f4_chip), "chip/w_feat", "expected dtype |i1", "'<f4'")

    def f8_net(h):
        h["arrays"]["network/w_out"]["dtype"] = "<f8"

    refused(edited(valid, f8_net), "network/w_out", "expected dtype <f4", "'<f8'")

    def i4_thr(h):
        h["arrays"]["chip/thr_out"]["dtype"] = "<i4"

    refused(edited(valid, i4_thr), "chip/thr_out", "expected dtype <i2")


def test_wrong_array_shape_and_inconsistent_architecture(valid: bytes) -> None:
    def shape(h):
        h["arrays"]["network/w_out"]["shape"] = [5, 11]

    refused(edited(valid, shape), "inconsistent architecture", "network/w_out", "[5, 11]", "[5, 12]")

    def more_places(h):
        h["architecture"]["places"] = 6

    refused(edited(valid, more_places), "inconsistent architecture", "network/w_out", "[6, 12]")

    def fewer_places(h):
        h["places"] = h["places"][:4]

    refused(edited(valid, fewer_places), "inconsistent architecture", "4 places", "5 place neurons")

    def inputs(h):
        h["preprocessing"]["sensor_size"] = [4, 4]
        h["preprocessing"]["roi_cut"] = [3, 3]

    refused(edited(valid, inputs), "inconsistent architecture", "4x4 grid", "9 inputs")

    def nbytes(h):
        h["arrays"]["network/thr_out"]["nbytes"] = 16

    refused(edited(valid, nbytes), "network/thr_out", "nbytes 16", "(20)")

    def neuron(h):
        h["architecture"]["neuron"] = "lif"

    refused(edited(valid, neuron), "unsupported neuron model 'lif'")


def test_array_bounds(valid: bytes) -> None:
    header, payload = split(valid)

    def far(h):
        h["arrays"]["chip/thr_out"]["offset"] = len(payload)

    refused(edited(valid, far), "chip/thr_out", "outside the", f"{len(payload)}-byte payload")

    def huge(h):
        h["arrays"]["network/w_feat"]["offset"] = 2**70

    refused(edited(valid, huge), "network/w_feat", "outside")

    def negative(h):
        h["arrays"]["network/w_feat"]["offset"] = -8

    refused(edited(valid, negative), "network/w_feat", "offset -8")

    def misaligned(h):
        h["arrays"]["network/w_feat"]["offset"] = 4

    refused(edited(valid, misaligned), "offset 4", "multiple of 8")

    def overlap(h):
        h["arrays"]["network/w_out"]["offset"] = 8

    refused(edited(valid, overlap), "overlap")

    def payload_len(h):
        h["payload_nbytes"] = -1

    refused(edited(valid, payload_len), "payload_nbytes")


def test_nan_and_inf_in_float_arrays(valid: bytes) -> None:
    nan = struct.pack("<f", math.nan)
    refused(patch_payload(valid, "network/w_feat", 4, nan), "network.w_feat", "NaN")
    inf = struct.pack("<f", math.inf)
    refused(patch_payload(valid, "network/thr_out", 0, inf), "network.thr_out", "infinite")
    refused(patch_payload(valid, "calibration/place_std", 8, inf), "calibration['place_std']")


def test_place_indices_in_order(valid: bytes) -> None:
    def swap(h):
        h["places"][0]["index"], h["places"][1]["index"] = 1, 0

    refused(edited(valid, swap), "indices must be 0..4 in order", "places[0] has index 1")

    def gap(h):
        h["places"][4]["index"] = 7

    refused(edited(valid, gap), "places[4] has index 7")


def test_calibration_table_consistency(valid: bytes) -> None:
    refused(edited(valid, lambda h: h["calibration"].append("gain")), "missing array 'calibration/gain'")
    refused(edited(valid, lambda h: h["calibration"].pop()), "unknown array 'calibration/place_std'")
    refused(edited(valid, lambda h: h["calibration"].append(3)), "calibration names")


def test_chip_scalars_out_of_range(valid: bytes) -> None:
    refused(edited(valid, lambda h: h["chip"].update(vmin_out=-40000)), "chip.vmin_out", "out of range")
    refused(edited(valid, lambda h: h["chip"].update(leak_feat=-1)), "chip.leak_feat", "out of range")
    refused(edited(valid, lambda h: h["chip"].update(scale_feat=0)), "chip.scale_feat", "> 0")


# ----- dumps refuses what loads would refuse ------------------------------------------


def _dumps_refused(m: PlaceMap, *words: str) -> None:
    with pytest.raises(MapError) as info:
        mf.dumps(m)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


def test_dumps_inconsistent_architecture(small_map: PlaceMap) -> None:
    m = copy.deepcopy(small_map)
    m.network.w_out = m.network.w_out[:, :11]
    _dumps_refused(m, "inconsistent architecture", "11 columns", "12 rows")
    m = copy.deepcopy(small_map)
    m.network.thr_out = m.network.thr_out[:4]
    _dumps_refused(m, "network.thr_out", "(4,)", "(5,)")
    m = copy.deepcopy(small_map)
    m.chip.thr_feat = m.chip.thr_feat[:-1]
    _dumps_refused(m, "chip.thr_feat", "(11,)", "(12,)")
    m = copy.deepcopy(small_map)
    m.places = m.places + [Place(5)]
    _dumps_refused(m, "6 places listed", "5 place neurons")
    m = copy.deepcopy(small_map)
    m.calibration["place_mean"] = np.zeros(6, np.float32)
    _dumps_refused(m, "calibration['place_mean']", "(5,)", "(6,)")


def test_dumps_int_ranges_and_dtypes(small_map: PlaceMap) -> None:
    m = copy.deepcopy(small_map)
    m.chip.w_feat = m.chip.w_feat.astype(np.int16)
    m.chip.w_feat[0, 0] = 200
    _dumps_refused(m, "chip.w_feat", "out of int8 range", "max 200")
    m = copy.deepcopy(small_map)
    m.chip.thr_out = m.chip.thr_out.astype(np.int32) + 40000
    _dumps_refused(m, "chip.thr_out", "out of int16 range")
    m = copy.deepcopy(small_map)
    m.chip.w_out = m.chip.w_out.astype(np.float32)
    _dumps_refused(m, "chip.w_out", "must be an integer array")


def test_dumps_bad_values(small_map: PlaceMap) -> None:
    m = copy.deepcopy(small_map)
    m.network.w_feat[1, 1] = np.nan
    _dumps_refused(m, "network.w_feat", "NaN")
    m = copy.deepcopy(small_map)
    m.network.w_feat = m.network.w_feat.astype(np.float64) * 1e300
    _dumps_refused(m, "network.w_feat", "overflows float32")
    m = copy.deepcopy(small_map)
    m.places[2] = Place(7)
    _dumps_refused(m, "places[2] has index 7")
    m = copy.deepcopy(small_map)
    m.training = {"loss": float("nan")}
    _dumps_refused(m, "training", "JSON")
    m = copy.deepcopy(small_map)
    m.matching = {"f": object()}
    _dumps_refused(m, "matching", "JSON")
    m = copy.deepcopy(small_map)
    m.preprocessing = replace(m.preprocessing, roi_cut=(3, 2))
    _dumps_refused(m, "does not fit")
    m = copy.deepcopy(small_map)
    m.preprocessing = replace(m.preprocessing, pixel=(1, 0))
    _dumps_refused(m, "preprocessing.pixel", "stride block")
    m = copy.deepcopy(small_map)
    m.network.input_scale = 0.0
    _dumps_refused(m, "network.input_scale")
    m = copy.deepcopy(small_map)
    m.chip = ChipNetwork(m.chip.w_feat, m.chip.w_out, m.chip.thr_feat, m.chip.thr_out, vmin_feat=True)
    _dumps_refused(m, "chip.vmin_feat", "integer")


def test_validate(small_map: PlaceMap) -> None:
    mf.validate(small_map)
    small_map.places = []
    with pytest.raises(MapError, match="0 places listed"):
        mf.validate(small_map)


# ----- load() turns every OS problem into a MapError naming the path ------------------


def test_load_missing_and_odd_paths(tmp_path, valid: bytes) -> None:
    missing = tmp_path / "nope.lensmap"
    with pytest.raises(MapError) as info:
        mf.load(missing)
    assert str(missing) in str(info.value)
    with pytest.raises(MapError, match="not a regular file"):
        mf.load(tmp_path)
    bad = tmp_path / "bad.lensmap"
    bad.write_bytes(valid[:-5])
    with pytest.raises(MapError) as info:
        mf.load(bad)
    assert str(bad) in str(info.value) and "truncated" in str(info.value)
    with pytest.raises(MapError):
        mf.load("a\0b")


# ----- fuzzing: only MapError, never anything else ------------------------------------


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@FUZZ
@given(st.binary(max_size=512))
def test_fuzz_random_bytes(data: bytes) -> None:
    loads_or_maperror(data)
    loads_or_maperror(b"LENSMAP\x00" + data)
    loads_or_maperror(b"LENSMAP\x00\x01\x00\x00\x00" + data)


mutation = st.tuples(st.sampled_from(["flip", "insert", "delete", "truncate"]), st.integers(0, 2**31), st.binary(min_size=1, max_size=4))


def _mutate(data: bytes, ops: list[tuple[str, int, bytes]]) -> bytes:
    for op, pos, blob in ops:
        i = pos % (len(data) + 1)
        if op == "flip" and i < len(data):
            data = data[:i] + bytes([data[i] ^ (blob[0] or 1)]) + data[i + 1 :]
        elif op == "insert":
            data = data[:i] + blob + data[i:]
        elif op == "delete":
            data = data[:i] + data[i + len(blob) :]
        elif op == "truncate":
            data = data[:i]
    return data


@FUZZ
@given(st.lists(mutation, min_size=1, max_size=4), st.booleans())
def test_fuzz_mutated_file(valid: bytes, ops: list[tuple[str, int, bytes]], rehash: bool) -> None:
    data = _mutate(valid, ops)
    if rehash and len(data) > 32:  # get past the hash check to the parser proper
        data = data[:-32] + hashlib.sha256(data[:-32]).digest()
    loads_or_maperror(data)


@FUZZ
@given(json_values)
def test_fuzz_header_replaced_by_random_json(valid: bytes, value: Any) -> None:
    _, payload = split(valid)
    loads_or_maperror(build(value, payload))
    if isinstance(value, dict):
        value["payload_nbytes"] = len(payload)
        loads_or_maperror(build(value, payload))


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


@FUZZ
@given(st.data())
def test_fuzz_header_leaf_replaced(valid: bytes, data: st.DataObject) -> None:
    header, payload = split(valid)
    path = data.draw(st.sampled_from(_paths(header)[1:]))
    parent = header
    for k in path[:-1]:
        parent = parent[k]
    if data.draw(st.booleans()):
        parent[path[-1]] = data.draw(json_values)
    elif isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent.pop(path[-1])
    loads_or_maperror(build(header, payload))


@pytest.mark.parametrize("where", ["position", "input_scale"])
def test_integers_beyond_the_float_range_are_map_errors(valid: bytes, where: str) -> None:
    """JSON integers have no size limit; float() of 10**400 raises OverflowError (found by tools/fuzz.py)."""
    def edit(h):
        if where == "position":
            h["places"][0]["position"] = [10**400, 0]
        else:
            h["network"]["input_scale"] = 10**400

    with pytest.raises(MapError, match="position must be a pair of numbers|beyond the range of a float"):
        mf.loads(edited(valid, edit))


def test_a_lone_surrogate_in_any_string_of_a_map_is_refused_on_save_and_on_load(small_map: PlaceMap) -> None:
    """issue 19: a place named "\\ud800" was validated and loaded, then 43 of 96 bins failed
    to publish. Every string of a map is valid UTF-8, or the map is refused."""
    bad = replace(small_map, places=[replace(p, name="\ud800") if p.index == 0 else p for p in small_map.places])
    with pytest.raises(MapError, match="not valid UTF-8"):
        mf.validate(bad)
    with pytest.raises(MapError, match="not valid UTF-8"):
        mf.validate(replace(small_map, training={"note\udcff": 1}))
    with pytest.raises(MapError, match="not valid UTF-8"):
        mf.validate(replace(small_map, source="rec\udcff.npz"))
    data = mf.dumps(small_map)

    def name_it(h: dict) -> None:
        h["places"][0]["name"] = "\ud800"  # json.dumps writes the escape \ud800: valid JSON

    with pytest.raises(MapError, match="places\\[0\\].name is not valid UTF-8"):
        mf.loads(edited(data, name_it))
