#!/usr/bin/env python3
"""Fuzz every parser that takes input from a user or a peer; count what comes out.

Each target starts from valid inputs and mutates them with a seeded mutator: plain byte
mutations (bit flips, interesting values, inserts, deletes, splices, truncation) and
structure-aware ones that keep the outer layers intact so the inner checks are reached
(a map is re-hashed after its header is edited, a .pth or .npz is re-zipped around a
mutated record, a msgpack message is re-packed after its tree is edited, a TOML file gets
5000-digit integers and 10 000-deep arrays). Every case ends one of three ways:

* ``accepted`` - the parser returned a value;
* ``refused``  - it raised the target's own LensdError subclass (MapError, PthError,
  EventError, ConfigError, ProtocolError);
* anything else is a bug: the input is saved under ``--out`` with its traceback, and the
  tool exits 1. A case slower than ``--slow-s`` is saved too (and counted as ``slow``).

    python tools/fuzz.py                          # 10^5 cases per target, all targets
    python tools/fuzz.py --target map --cases 2000 --seed 7
    python tools/fuzz.py --json                   # one JSON object on the last line

``map`` goes through ``mapfile.loads`` and, where ``lensd.daemon.localiser`` exists, on to a swap
on a live Localiser (the daemon's own path). tests/test_fuzz.py runs a few hundred cases
per target in CI.
"""
from __future__ import annotations

import argparse
import collections
import hashlib
import io
import json
import os
import pickle
import resource
import signal
import struct
import sys
import tempfile
import time
import traceback
import types
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lensd.errors import LensdError  # noqa: E402

INTERESTING_INTS = [0, 1, -1, 2, 7, 8, 127, 128, 255, 256, -128, 32767, 65535, 65536, 2**31 - 1, -(2**31),
                    2**32, 2**53, 2**62, 2**63 - 1, -(2**63), 2**64 - 1, 10**30]
INTERESTING_BYTES = [0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF, 0x20, 0x22, 0x2C, 0x0A, 0x5B, 0x7B]
INTERESTING_TEXT = ["0", "-1", "1e308", "-1e308", "nan", "inf", "9" * 5000, "9" * 400, "18446744073709551616",
                    "-9223372036854775809", "\x00", "\x1b]0;PWNED\x07", "é", "\ud800", "", " ", ",", "\"", "'", "[", "{",
                    "[" * 3000, "{a=" * 3000, "x" * 70000, "a." * 2000 + "a", "true", "1.5", "0x10", "1_000"]


# ----------------------------------------------------------------------------- mutators


class Mutator:
    """Seeded byte- and text-level mutations."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def randint(self, lo: int, hi: int) -> int:
        return int(self.rng.integers(lo, hi))

    def choice(self, seq):
        return seq[self.randint(0, len(seq))]

    def bytes(self, data: bytes, pool: list[bytes] | None = None, rounds: int | None = None) -> bytes:
        b = bytearray(data)
        for _ in range(rounds or self.randint(1, 5)):
            op = self.randint(0, 9)
            n = len(b)
            if op == 0 and n:  # bit flips
                for _ in range(self.randint(1, 9)):
                    i = self.randint(0, n)
                    b[i] ^= 1 << self.randint(0, 8)
            elif op == 1 and n:  # interesting bytes
                for _ in range(self.randint(1, 4)):
                    b[self.randint(0, n)] = self.choice(INTERESTING_BYTES)
            elif op == 2:  # insert random bytes
                i = self.randint(0, n + 1)
                b[i:i] = self.rng.integers(0, 256, self.randint(1, 64), dtype=np.uint8).tobytes()
            elif op == 3 and n:  # delete a slice
                i = self.randint(0, n)
                del b[i : i + self.randint(1, max(2, n // 8))]
            elif op == 4 and n:  # duplicate a slice
                i = self.randint(0, n)
                j = min(n, i + self.randint(1, 256))
                k = self.randint(0, n + 1)
                b[k:k] = b[i:j]
            elif op == 5 and n:  # truncate
                del b[self.randint(0, n) :]
            elif op == 6 and n >= 4:  # overwrite a little-endian integer
                i = self.randint(0, n - 3)
                w = self.choice([1, 2, 4, 8])
                v = self.choice(INTERESTING_INTS) % (1 << (8 * w))
                b[i : i + w] = v.to_bytes(w, "little")[: max(0, min(w, n - i))]
            elif op == 7 and pool:  # splice with another input
                other = self.choice(pool)
                i, j = self.randint(0, n + 1), self.randint(0, len(other) + 1)
                b = b[:i] + bytearray(other[j:])
            elif op == 8 and n:  # a run of one byte
                i = self.randint(0, n)
                b[i : i + self.randint(1, 64)] = bytes([self.choice(INTERESTING_BYTES)]) * self.randint(1, 64)
        return bytes(b)

    def text(self, text: str, rounds: int | None = None) -> str:
        """Mutations that keep text mostly text: replace numbers, words, lines."""
        import re

        for _ in range(rounds or self.randint(1, 4)):
            op = self.randint(0, 6)
            lines = text.split("\n")
            if op == 0:
                nums = list(re.finditer(r"-?\d+(\.\d+)?", text))
                if nums:
                    m = self.choice(nums)
                    text = text[: m.start()] + self.choice(INTERESTING_TEXT) + text[m.end() :]
            elif op == 1 and lines:
                i = self.randint(0, len(lines))
                lines.insert(i, lines[self.randint(0, len(lines))])
                text = "\n".join(lines)
            elif op == 2 and lines:
                del lines[self.randint(0, len(lines))]
                text = "\n".join(lines)
            elif op == 3:
                i = self.randint(0, len(text) + 1)
                text = text[:i] + self.choice(INTERESTING_TEXT) + text[i:]
            elif op == 4:
                words = list(re.finditer(r"[A-Za-z_]+", text))
                if words:
                    m = self.choice(words)
                    text = text[: m.start()] + self.choice(["t", "x", "y", "p", "ts", "on", "events", "é", ""]) + text[m.end() :]
            else:
                text = self.bytes(text.encode("utf-8", "surrogatepass"), rounds=1).decode("utf-8", "replace")
        return text

    def value(self, v: Any, depth: int = 0) -> Any:
        """A replacement for a JSON/msgpack value: of another type, extreme, or nested."""
        op = self.randint(0, 12)
        if op == 0:
            return self.choice(INTERESTING_INTS)
        if op == 1:
            return self.choice([0.0, -0.0, 1e308, -1e308, float("nan"), float("inf"), 1e-320, 0.5])
        if op == 2:
            return self.choice(INTERESTING_TEXT[:20])
        if op == 3:
            return None
        if op == 4:
            return self.choice([True, False])
        if op == 5:
            return []
        if op == 6:
            return {}
        if op == 7:
            deep: Any = 0
            for _ in range(self.randint(1, 300)):
                deep = [deep]
            return deep
        if op == 8:  # a long list (of a small value: trees must not grow without bound)
            small = v if isinstance(v, (int, float, str, bool, type(None))) and len(str(v)) < 100 else 0
            return [small] * self.randint(0, 2000)
        if op == 9:
            return "x" * self.randint(0, 100_000)
        if op == 10 and isinstance(v, (int, float)) and not isinstance(v, bool):
            return -v if self.randint(0, 2) else v * self.choice([2, 10, 1000, 2**20])
        return {"\x1b]0;x\x07": v, "a" * self.randint(1, 300): 1}

    def tree(self, obj: Any) -> Any:
        """Edit a random node of a JSON-like tree (copy), a few times."""
        import copy

        obj = copy.deepcopy(obj)
        for _ in range(self.randint(1, 4)):
            obj = self._edit(obj, 0)
        return obj

    def _edit(self, node: Any, depth: int) -> Any:
        if isinstance(node, dict) and node and self.randint(0, 4) and depth < 12:
            k = self.choice(list(node))
            op = self.randint(0, 8)
            if op == 0:
                del node[k]
            elif op == 1:
                node[self.choice(["extra", k + "_", "\x1b[2J", "", "a" * 200])] = self.value(node[k])
            else:
                node[k] = self._edit(node[k], depth + 1)
            return node
        if isinstance(node, list) and node and self.randint(0, 4) and depth < 12:
            i = self.randint(0, len(node))
            op = self.randint(0, 6)
            if op == 0:
                del node[i]
            elif op == 1:
                node.append(self.value(node[i]))
            else:
                node[i] = self._edit(node[i], depth + 1)
            return node
        return self.value(node)


# ----------------------------------------------------------------------------- targets


@dataclass
class Case:
    data: bytes
    ext: str = ""
    note: str = ""


class Target:
    name = ""
    expected: type[BaseException] = LensdError

    def __init__(self, work: Path) -> None:
        self.work = work

    def case(self, mut: Mutator) -> Case:
        raise NotImplementedError

    def run(self, case: Case) -> None:
        raise NotImplementedError

    def file(self, case: Case) -> Path:
        p = self.work / f"case{case.ext}"
        p.write_bytes(case.data)
        return p


# --- maps


def _small_maps() -> list[bytes]:
    from lensd.core.network import TrainConfig
    from lensd.io.mapfile import Place, Preprocessing, dumps
    from lensd.maps import pipeline

    out = []
    for seed, (inputs, places, pre) in enumerate([
        (100, 8, Preprocessing()),
        (49, 6, Preprocessing(sensor_size=(7, 7), roi_origin=(0, 0), roi_cut=(6, 6), stride=1, pixel=(0, 0))),
        (100, 12, Preprocessing(hot_pixel_hz=200.0)),
    ]):
        rng = np.random.default_rng(seed)
        counts = rng.poisson(20 * rng.gamma(2.0, 0.5, (places, inputs))).astype(float)
        m = pipeline.make_map(counts, TrainConfig(seed=seed, features=16), preprocessing=pre,
                              places=[Place(i, name=f"p{i}", position=(float(i), 0.0)) for i in range(places)],
                              sequence_length=3, source="fuzz seed")
        out.append(dumps(m))
    return out


def _split_map(data: bytes) -> tuple[dict, bytes]:
    from lensd.io import mapfile as mf

    _, _, _, hlen = mf._PREAMBLE.unpack_from(data)
    header = json.loads(data[mf._PREAMBLE.size : mf._PREAMBLE.size + hlen])
    return header, data[mf._PREAMBLE.size + hlen : -mf._HASH_BYTES]


def _join_map(header: dict, payload: bytes, *, fix_sizes: bool = True) -> bytes:
    from lensd.io import mapfile as mf

    if fix_sizes and isinstance(header, dict):
        header = dict(header, payload_nbytes=len(payload))
    try:
        text = json.dumps(header, sort_keys=True, separators=(",", ":"))
    except (TypeError, ValueError):
        text = json.dumps(header, separators=(",", ":"), default=str)
    hb = text.encode("utf-8", "surrogatepass")
    body = mf._PREAMBLE.pack(mf.MAGIC, mf.FORMAT_VERSION, 0, len(hb)) + hb + payload
    return body + hashlib.sha256(body).digest()


class MapTarget(Target):
    """``mapfile.loads``; accepted maps then go to a swap on a live Localiser when that
    module exists (``lensd.daemon.localiser``), as the daemon does with a map it is sent."""

    name = "map"

    def __init__(self, work: Path) -> None:
        super().__init__(work)
        from lensd.io.mapfile import MapError

        self.expected = MapError
        self.seeds = _small_maps()
        self.parts = [_split_map(s) for s in self.seeds]
        self.swap = _localiser_swap()
        self.stages: collections.Counter = collections.Counter()
        if self.swap is None:
            print("fuzz: lensd.localiser absent: maps go through mapfile.loads only", file=sys.stderr)

    def case(self, mut: Mutator) -> Case:
        op = mut.randint(0, 10)
        if op < 2:
            return Case(mut.bytes(mut.choice(self.seeds), self.seeds), note="bytes")
        header, payload = mut.choice(self.parts)
        if op < 7:
            return Case(_join_map(mut.tree(header), payload, fix_sizes=mut.randint(0, 5) > 0), note="header tree")
        if op < 9:
            return Case(_join_map(header, mut.bytes(payload, rounds=1), fix_sizes=mut.randint(0, 3) > 0), note="payload")
        text = json.dumps(header, sort_keys=True, separators=(",", ":"))
        return Case(_join_map_text(mut.text(text), payload), note="header text")

    def run(self, case: Case) -> None:
        from lensd.io import mapfile

        try:
            m = mapfile.loads(case.data)
        except mapfile.MapError:
            self.stages["refused by mapfile.loads"] += 1
            raise
        if self.swap is not None:
            self.swap(m, case.data, self.stages)


def _join_map_text(text: str, payload: bytes) -> bytes:
    from lensd.io import mapfile as mf

    hb = text.encode("utf-8", "surrogatepass")
    body = mf._PREAMBLE.pack(mf.MAGIC, mf.FORMAT_VERSION, 0, len(hb)) + hb + payload
    return body + hashlib.sha256(body).digest()


def _localiser_swap() -> Callable[[Any, bytes], None] | None:
    """The daemon's swap path, when lensd.localiser exists (see MapTarget)."""
    try:
        from lensd.daemon import localiser  # noqa: F401
    except ImportError:
        return None
    return _swap_hook(localiser)


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _swap_hook(localiser: types.ModuleType) -> Callable[[Any, bytes], None] | None:
    """What the daemon does with a map it accepted: ``prepare_map`` (MapError if unusable),
    the device's ``load_map`` (DeviceMapError if it cannot run it), the swap on a live
    Localiser (one that has been localising with another map), then bins closed on the
    device's output and each estimate encoded as the place message the daemon would send.
    Anything raised after the map was accepted is a bug: that map would stop the loop
    (or, since the split, be rolled back after failing in use)."""
    from lensd.bus import protocol
    from lensd.config import MatcherConfig
    from lensd.core.events import EVENT_DTYPE
    from lensd.devices.base import DeviceMapError
    from lensd.devices.sim import SimDevice, source_from_events

    rng = np.random.default_rng(0)
    n = 40_000
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, 2_000_000, n))
    ev["x"], ev["y"], ev["p"] = rng.integers(0, 128, n), rng.integers(0, 128, n), rng.integers(0, 2, n)
    small = ev.copy()
    small["x"] %= 7
    small["y"] %= 7
    cfg = MatcherConfig()
    previous = localiser.prepare_map(_small_maps()[0], "previous", cfg)

    def swap(m, data: bytes, stages: collections.Counter) -> None:
        try:
            lm = localiser.prepare_map(data, "fuzz", cfg)
        except MapErrorType:
            stages["refused by prepare_map"] += 1
            raise
        side = tuple(m.preprocessing.sensor_size)
        clock = _Clock()
        dev = SimDevice(source_from_events(ev if min(side) >= 128 else small, loop=True), speed=1.0, clock=clock)
        try:
            dev.load_map(lm.map)
        except DeviceMapError as e:
            stages["refused by the device's load_map"] += 1
            raise MapErrorType(f"device refused it: {e}") from None
        # accepted: from here on nothing may raise
        try:
            loc = localiser.Localiser(cfg)
            loc.swap(previous)
            loc.swap(lm)
            for b in range(3):
                clock.t += 1.0
                spikes, wm = dev.read(0.0)
                est = loc.close_bin(spikes, b * 1_000_000, 1_000_000, bin_index=b, input_events=len(spikes))
                protocol.encode(protocol.stamp(est.body(closed_mono=1.0, latency_ms=0.1), protocol.SCHEMA_PLACE,
                                               "r" * 64, 2**63 - 1))
        except Exception as e:
            stages["failed in use (bug)"] += 1
            raise AcceptedMapFailed(f"accepted map failed in use: {type(e).__name__}: {e}") from e
        stages["swapped and localised"] += 1

    from lensd.io.mapfile import MapError as MapErrorType

    return swap


class AcceptedMapFailed(Exception):
    """A map that prepare_map and load_map accepted failed in use (a bug)."""


# --- .pth


def _pickle_state_dict(tensors: dict[str, tuple[str, np.ndarray, int, tuple, tuple]], *, protocol: int = 2,
                       extra_global: tuple[str, str] | None = None) -> tuple[bytes, dict[str, bytes]]:
    """A state-dict pickle as torch.save writes it (stand-in torch classes, only named)."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*a):  # pragma: no cover - named only
        raise AssertionError

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    for n in ("FloatStorage", "DoubleStorage", "LongStorage"):
        setattr(torch, n, type(n, (), {"__module__": "torch"}))

    class Storage:
        def __init__(self, key, typ, values):
            self.key, self.typ, self.values = key, typ, values

    class Tensor:
        def __init__(self, st, off, size, stride):
            self.args = (st, off, size, stride)

        def __reduce__(self):
            return (utils._rebuild_tensor_v2, (*self.args, False, collections.OrderedDict()))

    records: dict[str, bytes] = {}
    sd: Any = collections.OrderedDict()
    for i, (name, (typ, values, off, size, stride)) in enumerate(tensors.items()):
        st = Storage(str(i), typ, values)
        records[str(i)] = values.tobytes()
        sd[name] = Tensor(st, off, size, stride)
    if extra_global:
        sd["evil"] = _Evil(*extra_global)

    class P(pickle.Pickler):
        def persistent_id(self, obj):
            if isinstance(obj, Storage):
                return ("storage", getattr(torch, obj.typ), obj.key, "cpu", obj.values.size)
            return None

    saved = {k: sys.modules.get(k) for k in ("torch", "torch._utils")}
    sys.modules["torch"], sys.modules["torch._utils"] = torch, utils
    try:
        buf = io.BytesIO()
        P(buf, protocol=protocol).dump(sd)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    return buf.getvalue(), records


class _Evil:
    """Pickles as a call of ``module.name`` (never called here: lensd must refuse it)."""

    def __init__(self, module: str, name: str) -> None:
        self.module, self.name = module, name

    def __reduce__(self):
        return (_named(self.module, self.name), ("echo fuzz",))


def _named(module: str, name: str):
    mod = sys.modules.get(module)
    if mod is None:
        mod = types.ModuleType(module)
        sys.modules[module] = mod
    if not hasattr(mod, name):
        def f(*a):  # pragma: no cover - named only
            raise AssertionError
        f.__module__, f.__qualname__ = module, name
        setattr(mod, name, f)
    return getattr(mod, name)


def _lens_tensors(rng: np.random.Generator, inputs: int = 49, feats: int = 8, places: int = 5):
    wf = rng.standard_normal((feats, inputs)).astype(np.float32)
    wo = rng.standard_normal((places, feats)).astype(np.float32)
    return {
        "feature_layer.w.weight": ("FloatStorage", wf.ravel(), 0, wf.shape, (inputs, 1)),
        "output_layer.w.weight": ("FloatStorage", wo.ravel(), 0, wo.shape, (feats, 1)),
        "feature_layer.thr": ("FloatStorage", np.ones(feats, np.float32), 0, (feats,), (1,)),
        "output_layer.thr": ("FloatStorage", np.ones(places, np.float32), 0, (places,), (1,)),
    }


def _zip_pth(pkl: bytes, records: dict[str, bytes], *, method: int = zipfile.ZIP_STORED, prefix: str = "archive",
             extra: dict[str, bytes] | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=method) as z:
        z.writestr(f"{prefix}/data.pkl", pkl)
        z.writestr(f"{prefix}/byteorder", b"little")
        for k, v in records.items():
            z.writestr(f"{prefix}/data/{k}", v)
        z.writestr(f"{prefix}/version", b"3\n")
        for k, v in (extra or {}).items():
            z.writestr(k, v)
    return buf.getvalue()


class PthTarget(Target):
    """``pth.import_lens_pth`` (read_state_dict, then the LENS checks and quantisation)."""

    name = "pth"

    def __init__(self, work: Path) -> None:
        super().__init__(work)
        from lensd.io.pth import PthError

        self.expected = PthError
        rng = np.random.default_rng(0)
        self.models = []
        for inputs, feats, places in ((49, 8, 5), (100, 12, 7), (16, 4, 3)):
            pkl, rec = _pickle_state_dict(_lens_tensors(rng, inputs, feats, places))
            self.models.append((pkl, rec))
        evil = [("os", "system"), ("builtins", "eval"), ("subprocess", "Popen"), ("torch", "load"),
                ("numpy", "frombuffer"), ("posix", "system")]
        for g in evil:
            pkl, rec = _pickle_state_dict(_lens_tensors(rng), extra_global=g)
            self.models.append((pkl, rec))
        self.seeds = [_zip_pth(p, r) for p, r in self.models]

    def case(self, mut: Mutator) -> Case:
        op = mut.randint(0, 10)
        if op < 3:
            return Case(mut.bytes(mut.choice(self.seeds), self.seeds), ".pth", "zip bytes")
        pkl, rec = mut.choice(self.models)
        rec = dict(rec)
        if op < 7:
            pkl = mut.bytes(pkl, rounds=mut.randint(1, 3))
        elif op < 9 and rec:
            k = mut.choice(sorted(rec))
            rec[k] = mut.bytes(rec[k], rounds=1)
        method = mut.choice([zipfile.ZIP_STORED] * 6 + [zipfile.ZIP_DEFLATED] * 2 + [zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA])
        extra = {"archive/data/99": b"\0" * mut.randint(0, 5000)} if mut.randint(0, 8) == 0 else None
        prefix = mut.choice(["archive"] * 8 + ["", "a/b", "x" * 300])
        return Case(_zip_pth(pkl, rec, method=method, prefix=prefix, extra=extra), ".pth", "pickle/records")

    def run(self, case: Case) -> None:
        from lensd.io.pth import import_lens_pth

        import_lens_pth(self.file(case))


# --- event files


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _npy_with_header(header: str, data: bytes) -> bytes:
    hb = header.encode("latin1", "replace")
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hb) % 65536) + hb + data


def _zip(members: dict[str, bytes], method: int) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=method) as z:
        for k, v in members.items():
            z.writestr(k, v)
    return buf.getvalue()


class EventsTarget(Target):
    """``events.read_events`` and the streamed reader (``open_events(...).scan()``) on
    .npy, .npz and .csv files."""

    name = "events"

    def __init__(self, work: Path) -> None:
        super().__init__(work)
        from lensd.core.events import EVENT_DTYPE, EventError

        self.expected = EventError
        rng = np.random.default_rng(0)
        self.arrays = []
        for n in (0, 1, 7, 300, 2000):
            ev = np.zeros(n, EVENT_DTYPE)
            ev["t"] = np.sort(rng.integers(0, 3_000_000, n))
            ev["x"], ev["y"], ev["p"] = rng.integers(0, 128, n), rng.integers(0, 128, n), rng.integers(0, 2, n)
            self.arrays.append(ev)
        tonic = np.zeros(50, dtype=[("x", "<i2"), ("y", "<i2"), ("ts", "<f8"), ("polarity", "?")])
        tonic["ts"] = np.linspace(0, 1, 50)
        self.arrays.append(tonic)

    def _csv(self, ev: np.ndarray, header: bool) -> str:
        names = ev.dtype.names
        lines = [",".join(names)] if header else []
        lines += [",".join(str(int(r[n])) for n in names) for r in ev[:300]]
        return "\n".join(lines) + "\n"

    def case(self, mut: Mutator) -> Case:
        ev = mut.choice(self.arrays)
        kind = mut.randint(0, 3)
        op = mut.randint(0, 4)
        if kind == 0:  # .npy
            raw = _npy_bytes(ev)
            if op == 0:
                return Case(mut.bytes(raw), ".npy", "npy bytes")
            if op == 1:  # header text
                hlen = struct.unpack_from("<H", raw, 8)[0]
                head = raw[10 : 10 + hlen].decode("latin1")
                return Case(_npy_with_header(mut.text(head), raw[10 + hlen :]), ".npy", "npy header")
            if op == 2:  # a header claiming a huge or odd shape
                n = mut.choice([0, 1, len(ev) + 1, 2**31, 2**40, 2**62, -1])
                descr = mut.choice([repr(np.lib.format.dtype_to_descr(ev.dtype)), "'<f8'", "'|O'", "[('t', '<i8', (3,))]",
                                    "'V0'", "[('t','<i8'),('x','<u2'),('y','<u2'),('p','|u1'),('t','<i8')]",
                                    "[('" + "t" * 500 + "', '<i8')]", "'<M8[us]'", "'S0'", "[]"])
                head = f"{{'descr': {descr}, 'fortran_order': {mut.choice(['False', 'True', '0'])}, 'shape': ({n},), }}"
                return Case(_npy_with_header(head.ljust(118) + "\n", ev.tobytes()), ".npy", "npy shape")
            return Case(mut.bytes(raw, rounds=1), ".npy", "npy data")
        if kind == 1:  # .npz
            if op < 2:
                members = {"events.npy": _npy_bytes(ev)}
            else:
                cols = [ev[n] for n in ev.dtype.names]
                members = {f"{n}.npy": _npy_bytes(c) for n, c in zip(mut.choice([list("txyp"), ["ts", "x", "y", "on"],
                                                                                    list(ev.dtype.names)]), cols)}
            if mut.randint(0, 2):
                k = mut.choice(sorted(members))
                members[k] = mut.bytes(members[k], rounds=mut.randint(1, 3))
            method = mut.choice([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2,
                                 zipfile.ZIP_LZMA])
            data = _zip(members, method)
            if op == 3:
                data = mut.bytes(data)
            return Case(data, ".npz", "npz")
        text = self._csv(ev, header=mut.randint(0, 2) == 0)
        if op == 0:
            return Case(mut.bytes(text.encode()), ".csv", "csv bytes")
        return Case(mut.text(text).encode("utf-8", "surrogatepass"), ".csv", "csv text")

    def run(self, case: Case) -> None:
        from lensd.io import eventfiles as events

        p = self.file(case)
        events.read_events(p)
        if hasattr(events, "open_events"):  # the streamed reader (absent before it existed)
            events.open_events(p, chunk_events=64).scan()


# --- config


class ConfigTarget(Target):
    """``config.load_config`` on mutated TOML, and ``parse_override`` + overrides."""

    name = "config"

    def __init__(self, work: Path) -> None:
        super().__init__(work)
        from lensd.config import ConfigError

        self.expected = ConfigError
        doc = Path(__file__).resolve().parents[1] / "config" / "lensd.toml"
        self.seeds = [doc.read_text() if doc.is_file() else ""]
        self.seeds += [
            '[device.sim]\nsource = "events"\npath = "x.npz"\nspeed = 10.0\n',
            '[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7447"]\n[matcher]\ntop_k = 3\n',
            'robot_id = "r1"\n[map]\nmax_bytes = 1000\n',
        ]

    def case(self, mut: Mutator) -> Case:
        op = mut.randint(0, 10)
        seed = mut.choice(self.seeds)
        if op == 0:
            return Case(mut.bytes(seed.encode()), ".toml", "bytes")
        if op == 1:
            key = mut.choice(["robot_id", "device.sim.speed", "matcher.top_k", "zenoh.listen", "log.level",
                              "device.sim.seed", "a.b.c", "map.max_bytes", "x" * 200])
            return Case(f"{key}={mut.choice(INTERESTING_TEXT)}".encode("utf-8", "surrogatepass"), "override", "override")
        return Case(mut.text(seed).encode("utf-8", "surrogatepass"), ".toml", "text")

    def run(self, case: Case) -> None:
        from lensd.config import load_config, parse_override

        if case.ext == "override":
            k, v = parse_override(case.data.decode("utf-8", "surrogatepass"))
            load_config(None, {k: v})
        else:
            load_config(self.file(case))


# --- bus payloads


def _bus_seeds() -> list[dict]:
    from lensd.bus import protocol as P

    def stamped(body, schema):
        return P.stamp(body, schema, "r1", 3, wall=1_700_000_000.5, mono=123.25)

    makers = [
        (P.SCHEMA_PLACE, lambda: P.place_body(
            bin=17, bin_start_us=17_000_000, bin_end_us=18_000_000, status="ok", place=42, name="corridor-3",
            position=(12.5, -3.0), score=0.9, margin=0.1, top_k=[(42, 0.9), (41, 0.7)], warmup=False, bins_seen=17,
            sequence_length=4, spikes=311, map_id="9f2c01ab")),
        (P.SCHEMA_POSE, lambda: P.pose_body(status="tracking", position=(1.0, 2.0), velocity=(0.1, 0.0),
                                            covariance=[[0.25, 0.0], [0.0, 0.25]], place=4.2, map_id="9f2c01ab")),
        (P.SCHEMA_POWER, lambda: P.power_body(tracks={"io": 1e-4, "ram": 2e-4, "logic": 3e-4, "vddd": 1e-4, "vdda": 1e-4},
                                              source="model", period_s=1.0)),
        (P.SCHEMA_MAP, lambda: P.map_event_body(event="loaded", map_id="9f2c01ab", origin="/m/a.lensmap", swap_ms=3.2)),
        (P.SCHEMA_MAPINFO, lambda: P.map_summary(map_id="9f2c01ab", places=120, shape=(49, 200, 120), source="demo")),
        (P.SCHEMA_ERROR, lambda: P.error_body("rejected", "remote load disabled", "lensd/r1/map/load")),
    ]
    out = []
    for schema, make in makers:
        try:
            msg = stamped(make(), schema)
            P.encode(msg)
            out.append(P.to_plain(msg))
        except Exception as e:  # a builder whose signature moved: fuzz the rest
            print(f"fuzz: bus seed {schema} skipped ({type(e).__name__}: {e})", file=sys.stderr)
    return out


class BusTarget(Target):
    """``protocol.decode`` of mutated and random msgpack."""

    name = "bus"

    def __init__(self, work: Path) -> None:
        super().__init__(work)
        import msgpack

        from lensd.bus.protocol import SCHEMAS, ProtocolError

        self.expected = ProtocolError
        self.msgpack = msgpack
        self.msgs = _bus_seeds()
        self.seeds = [msgpack.packb(m, use_bin_type=True) for m in self.msgs] or [b"\x80"]
        self.schemas = sorted(SCHEMAS) + [None]

    def _pack(self, obj: Any) -> bytes | None:
        try:
            return self.msgpack.packb(obj, use_bin_type=True)
        except (OverflowError, TypeError, ValueError):
            return None

    def case(self, mut: Mutator) -> Case:
        k = mut.randint(0, max(len(self.msgs), 1))
        msg = self.msgs[k] if self.msgs else {}
        schema = msg.get("schema") if mut.randint(0, 10) < 7 else mut.choice(self.schemas)
        note = schema if isinstance(schema, str) else ""
        op = mut.randint(0, 10)
        if op < 3 or not self.msgs:
            return Case(mut.bytes(self.seeds[k % len(self.seeds)], self.seeds), note, "bytes")
        if op < 9:
            data = self._pack(mut.tree(msg))
            if data is not None:
                return Case(data, note, "tree")
        # raw msgpack headers that claim more than they hold
        hdr = mut.choice([b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xdb\x7f\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                          b"\xc7\xff\x01", b"\xd4\xff\x00", b"\x91" * 2000 + b"\x00", b"\x81\xa1a" * 1000])
        return Case(hdr + mut.bytes(b"\x00" * mut.randint(0, 32), rounds=1), note, "header")

    def run(self, case: Case) -> None:
        from lensd.bus.protocol import decode

        decode(case.data, case.ext or None)


TARGETS: dict[str, type[Target]] = {t.name: t for t in (MapTarget, PthTarget, EventsTarget, ConfigTarget, BusTarget)}


# ----------------------------------------------------------------------------- the loop


class _Timeout(BaseException):
    pass


def _alarm(signum, frame):
    raise _Timeout()


@dataclass
class Report:
    target: str
    cases: int = 0
    counts: collections.Counter = field(default_factory=collections.Counter)
    bugs: list[str] = field(default_factory=list)
    seconds: float = 0.0
    slowest_ms: float = 0.0
    stages: collections.Counter | None = None

    def line(self) -> str:
        c = self.counts
        return (f"{self.target:7s} {self.cases:7d} cases  accepted {c['accepted']:6d}  refused {c['refused']:6d}  "
                f"bugs {c['bug']:3d}  slow {c['slow']:3d}  slowest {self.slowest_ms:7.1f} ms  "
                f"({self.cases / max(self.seconds, 1e-9):6.0f} cases/s)")


def fuzz(name: str, cases: int, seed: int, out: Path | None, *, slow_s: float = 2.0, timeout_s: int = 20,
         work: Path | None = None, quiet: bool = False) -> Report:
    """Run ``cases`` cases of target ``name``; bugs (and slow cases) saved under ``out``."""
    own = work is None
    work = work or Path(tempfile.mkdtemp(prefix=f"lensd-fuzz-{name}-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
    target = TARGETS[name](work)
    mut = Mutator(np.random.default_rng([seed, sum(map(ord, name))]))
    rep = Report(name)
    rep.stages = getattr(target, "stages", None)
    use_alarm = hasattr(signal, "SIGALRM") and timeout_s > 0
    if use_alarm:
        old = signal.signal(signal.SIGALRM, _alarm)
    t_start = time.perf_counter()
    try:
        for i in range(cases):
            case = target.case(mut)
            t0 = time.perf_counter()
            outcome, detail = "accepted", ""
            try:
                if use_alarm:
                    signal.alarm(timeout_s)
                target.run(case)
            except target.expected:
                outcome = "refused"
            except _Timeout:
                outcome, detail = "bug", f"hang: over {timeout_s} s\n"
            except KeyboardInterrupt:
                raise
            except BaseException:  # noqa: BLE001 - anything else is what we are looking for
                outcome, detail = "bug", traceback.format_exc()
            finally:
                if use_alarm:
                    signal.alarm(0)
            dt = time.perf_counter() - t0
            rep.slowest_ms = max(rep.slowest_ms, dt * 1000)
            rep.counts[outcome] += 1
            rep.cases += 1
            if dt > slow_s and outcome != "bug":
                rep.counts["slow"] += 1
                outcome, detail = "slow", f"slow: {dt:.2f} s ({outcome})\n"
            if outcome in ("bug", "slow"):
                _save(out, name, i, case, detail, rep)
                if not quiet:
                    first = detail.strip().splitlines()[-1] if detail.strip() else outcome
                    print(f"fuzz {name} case {i}: {outcome}: {first[:200]}", file=sys.stderr)
    finally:
        if use_alarm:
            signal.signal(signal.SIGALRM, old)
        rep.seconds = time.perf_counter() - t_start
        if own:
            import shutil

            shutil.rmtree(work, ignore_errors=True)
    return rep


def _save(out: Path | None, name: str, i: int, case: Case, detail: str, rep: Report) -> None:
    rep.bugs.append(detail)
    if out is None:
        return
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"{name}-{i:07d}"
    stem.with_suffix((case.ext if case.ext.startswith(".") else "") + ".input").write_bytes(case.data)
    stem.with_suffix(".txt").write_text(f"target {name}, case {i}, {case.note} {case.ext}\n{detail}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", action="append", choices=sorted(TARGETS), help="repeatable (default: all)")
    ap.add_argument("--cases", type=int, default=100_000, help="cases per target (default 10^5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("fuzz-findings"), help="where bugs and slow cases are saved")
    ap.add_argument("--slow-s", type=float, default=2.0, help="a case slower than this is saved as slow")
    ap.add_argument("--mem-gb", type=float, default=3.0, help="address-space limit, so a blow-up is a bug not a swap storm")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.mem_gb > 0:
        lim = int(a.mem_gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (lim, lim))
    reports = []
    for name in a.target or list(TARGETS):
        rep = fuzz(name, a.cases, a.seed, a.out, slow_s=a.slow_s)
        print(rep.line(), flush=True)
        if rep.stages:
            print("        " + ", ".join(f"{k}: {v}" for k, v in sorted(rep.stages.items())), flush=True)
        reports.append(rep)
    bugs = sum(r.counts["bug"] for r in reports)
    if a.json:
        print(json.dumps({r.target: {"cases": r.cases, **dict(r.counts), "seconds": round(r.seconds, 1),
                                      "slowest_ms": round(r.slowest_ms, 1), **({"stages": dict(r.stages)} if r.stages else {})}
                          for r in reports}))
    return 1 if bugs else 0


if __name__ == "__main__":
    sys.exit(main())
