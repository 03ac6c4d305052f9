"""The ``.lensatlas`` format: a route longer than one chip as consecutive segment maps.

One file a user copies and hot-loads like a map. Layout (little-endian):

- preamble: magic ``LENSATLS`` (8 bytes), format version (u16, 1), flags (u16, 0), header
  length (u32);
- the header, UTF-8 JSON: ``format_version``, ``places`` (atlas-wide places), ``overlap``
  (places every two consecutive segments share at least), ``segments`` (one entry per
  segment, in route order: ``first`` — the atlas place of the segment's place 0 —,
  ``places``, ``map_id``, ``offset`` and ``nbytes`` of its map in the payload), ``source``,
  ``created``;
- the payload: the segment maps, each a complete ``.lensmap`` file (own hash), back to back;
- sha256 of everything before it (32 bytes). ``atlas_id`` is its first 16 hex digits.

Validation (:func:`loads`) checks the container, then every segment as a map would be
checked, then the atlas: segment 0 starts at place 0, each next one starts after the one
before and overlaps it by at least ``overlap`` places, ``overlap`` holds two sequence
windows of every segment (a full window on both sides of each seam), the last ends at
``places``, and all segments share one front end and bin. Every refusal is an
:class:`AtlasError` that names the segment and why.
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import dataclass, field
from typing import Any

from lensd.io import mapfile
from lensd.io.mapfile import MapError, PlaceMap

MAGIC = b"LENSATLS"
FORMAT_VERSION = 1
SUFFIX = ".lensatlas"
_PREAMBLE = struct.Struct("<8sHHI")
_HASH = 32
MAX_SEGMENTS = 4096
_HEADER_KEYS = frozenset({"format_version", "places", "overlap", "segments", "source", "created"})
_SEGMENT_KEYS = frozenset({"first", "places", "map_id", "offset", "nbytes"})


class AtlasError(MapError):
    """An atlas that cannot be used (the message names the segment and the reason)."""


@dataclass
class Segment:
    first: int  # atlas place of the segment's place 0
    map: PlaceMap
    data: bytes  # the segment's .lensmap bytes
    map_id: str = ""

    @property
    def places(self) -> int:
        return int(self.map.shape[2])

    @property
    def stop(self) -> int:
        return self.first + self.places


@dataclass
class Atlas:
    segments: list[Segment]
    overlap: int
    source: str = ""
    created: str = field(default_factory=mapfile._utc_now)
    atlas_id: str = ""

    @property
    def places(self) -> int:
        return self.segments[-1].stop if self.segments else 0

    def seams(self) -> list[float]:
        """The swap point between segment k and k+1: the middle of their overlap (atlas places)."""
        return [(b.first + a.stop) / 2.0 for a, b in zip(self.segments, self.segments[1:])]

    def segment_of(self, place: float) -> int:
        """The segment whose side of the seams ``place`` lies on."""
        k = 0
        for j, s in enumerate(self.seams()):
            if place >= s:
                k = j + 1
        return k

    def summary(self) -> dict[str, Any]:
        return {"atlas_id": self.atlas_id, "places": self.places, "overlap": self.overlap,
                "segments": [[s.first, s.places, s.map_id] for s in self.segments]}


def route_places(atlas: Atlas) -> list:
    """The atlas's places in the atlas-wide frame: place i from the first segment that has it."""
    out: list = []
    for s in atlas.segments:
        for j, p in enumerate(s.map.places):
            if s.first + j >= len(out):
                out.append(p)
    return out


def is_atlas(data: bytes) -> bool:
    return bytes(data[: len(MAGIC)]) == MAGIC


def min_overlap(m: PlaceMap) -> int:
    """Two sequence windows of ``m`` (a full window on both sides of a seam)."""
    L = m.matching.get("sequence_length", 4)
    return 2 * int(L) if isinstance(L, int) and not isinstance(L, bool) and L > 0 else 8


def _check(atlas: Atlas) -> None:
    segs = atlas.segments
    if not segs:
        raise AtlasError("an atlas needs at least one segment")
    if len(segs) > MAX_SEGMENTS:
        raise AtlasError(f"{len(segs)} segments, more than {MAX_SEGMENTS}")
    if isinstance(atlas.overlap, bool) or not isinstance(atlas.overlap, int) or atlas.overlap < 0:
        raise AtlasError(f"overlap must be an integer >= 0, got {atlas.overlap!r:.40}")
    s0 = segs[0]
    if s0.first != 0:
        raise AtlasError(f"segment 0 starts at atlas place {s0.first}, not 0")
    pre0 = mapfile._pre_json(s0.map.preprocessing)
    for k, s in enumerate(segs):
        where = f"segment {k} (atlas places {s.first}..{s.stop - 1})"
        if k and mapfile._pre_json(s.map.preprocessing) != pre0:
            raise AtlasError(f"{where}: its front end (preprocessing) differs from segment 0's; one sensor, one front end")
        if k and s.map.kind != s0.map.kind:
            raise AtlasError(f"{where}: kind {s.map.kind} differs from segment 0's {s0.map.kind}")
        if len(segs) > 1 and atlas.overlap < min_overlap(s.map):
            raise AtlasError(f"{where}: the atlas overlap {atlas.overlap} is less than two of its sequence windows "
                             f"({min_overlap(s.map)}): no full window on both sides of a seam")
        if k:
            prev = segs[k - 1]
            if s.first <= prev.first:
                raise AtlasError(f"{where}: starts at or before segment {k - 1} (place {prev.first})")
            shared = prev.stop - s.first
            if shared < atlas.overlap:
                raise AtlasError(f"{where}: overlaps segment {k - 1} by {shared} places, the atlas needs {atlas.overlap}")
            if s.stop <= prev.stop:
                raise AtlasError(f"{where}: ends inside segment {k - 1} (which ends at {prev.stop - 1})")


def dumps(atlas: Atlas) -> bytes:
    for s in atlas.segments:
        if not s.data:
            s.data = mapfile.dumps(s.map)
        s.map_id = s.map_id or s.map.map_id
    _check(atlas)
    entries, off = [], 0
    for s in atlas.segments:
        entries.append({"first": s.first, "places": s.places, "map_id": s.map_id, "offset": off, "nbytes": len(s.data)})
        off += len(s.data)
    header = json.dumps({"format_version": FORMAT_VERSION, "places": atlas.places, "overlap": atlas.overlap,
                         "segments": entries, "source": atlas.source, "created": atlas.created},
                        sort_keys=True, separators=(",", ":")).encode()
    body = _PREAMBLE.pack(MAGIC, FORMAT_VERSION, 0, len(header)) + header + b"".join(s.data for s in atlas.segments)
    digest = hashlib.sha256(body).digest()
    atlas.atlas_id = digest.hex()[:16]
    return body + digest


def save(atlas: Atlas, path) -> None:
    data = dumps(atlas)
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _int(d: dict, key: str, where: str, lo: int = 0) -> int:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise AtlasError(f"header: {where}{key} must be an integer >= {lo}, got {v!r:.40}")
    return v


def loads(data: bytes, *, max_bytes: int = 16 * mapfile.DEFAULT_MAX_BYTES) -> Atlas:
    """Parse and fully check an atlas (every segment as a map, then the atlas). AtlasError only."""
    data = bytes(data)
    n = len(data)
    if n > max_bytes:
        raise AtlasError(f"file is {n} bytes, over the size limit of {max_bytes} bytes")
    if not is_atlas(data):
        raise AtlasError(f"bad magic {data[:8]!r}: not an atlas (expected {MAGIC!r})")
    if n < _PREAMBLE.size + _HASH:
        raise AtlasError(f"truncated: {n} bytes")
    _, version, flags, hlen = _PREAMBLE.unpack_from(data)
    if version != FORMAT_VERSION or flags:
        raise AtlasError(f"unsupported atlas format version {version} flags 0x{flags:04x} (this reader: {FORMAT_VERSION}, 0)")
    if hashlib.sha256(data[:-_HASH]).digest() != data[-_HASH:]:
        raise AtlasError("hash mismatch: the atlas is corrupted")
    end = _PREAMBLE.size + hlen
    if end > n - _HASH:
        raise AtlasError(f"truncated: a header of {hlen} bytes in {n} bytes")
    try:
        header = json.loads(data[_PREAMBLE.size:end])
    except ValueError as e:
        raise AtlasError(f"header is not JSON: {e}") from None
    if not isinstance(header, dict) or set(header) != _HEADER_KEYS:
        raise AtlasError(f"header must hold exactly {sorted(_HEADER_KEYS)}")
    entries = header["segments"]
    if not isinstance(entries, list) or not entries:
        raise AtlasError("header: segments must be a non-empty list")
    payload = data[end:-_HASH]
    segs, off = [], 0
    for k, e in enumerate(entries):
        where = f"segments[{k}]."
        if not isinstance(e, dict) or set(e) != _SEGMENT_KEYS:
            raise AtlasError(f"header: segment {k} must hold exactly {sorted(_SEGMENT_KEYS)}")
        first, places, o, nb = (_int(e, x, where) for x in ("first", "places", "offset", "nbytes"))
        if o != off or o + nb > len(payload):
            raise AtlasError(f"segment {k}: its bytes {o}..{o + nb} are not where the payload has them ({off}, {len(payload)})")
        off += nb
        try:
            m = mapfile.loads(payload[o:o + nb])
        except MapError as err:
            raise AtlasError(f"segment {k} (atlas places {first}..{first + places - 1}): {err}") from None
        mid = m.map_id
        if mid != e["map_id"]:
            raise AtlasError(f"segment {k}: its map is {mid}, the header says {e['map_id']!r:.40}")
        if m.shape[2] != places:
            raise AtlasError(f"segment {k}: its map has {m.shape[2]} places, the header says {places}")
        segs.append(Segment(first, m, payload[o:o + nb], mid))
    if off != len(payload):
        raise AtlasError(f"{len(payload) - off} payload bytes belong to no segment")
    atlas = Atlas(segs, _int(header, "overlap", ""), str(header["source"]), str(header["created"]),
                  hashlib.sha256(data[:-_HASH]).hexdigest()[:16])
    _check(atlas)
    if _int(header, "places", "") != atlas.places:
        raise AtlasError(f"header: places {header['places']} but the last segment ends at {atlas.places}")
    return atlas


def load(path, *, max_bytes: int = 16 * mapfile.DEFAULT_MAX_BYTES) -> Atlas:
    name = os.fspath(path)
    try:
        with open(name, "rb") as f:
            data = f.read(max_bytes + 1)
        return loads(data, max_bytes=max_bytes)
    except AtlasError as e:
        raise AtlasError(f"{name}: {e}") from None
    except OSError as e:
        raise AtlasError(f"{name}: cannot read: {e.strerror or e}") from None
