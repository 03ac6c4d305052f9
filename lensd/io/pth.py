"""Import original LENS models (PyTorch ``.pth`` state dicts) without torch and without pickle.

A ``torch.save`` file is a zip: ``<name>/data.pkl`` (a pickle describing the state dict)
and one raw ``<name>/data/<key>`` record per tensor storage. Unpickling runs whatever
callables the pickle names, so a downloaded model is code. This reader never hands the
pickle to :mod:`pickle`: it tokenises it with :func:`pickletools.genops` and interprets
only the data-building opcodes itself, on a stack of plain values. The only globals it
accepts are the handful a state dict needs, and each maps to a local stand-in that builds
numpy arrays from the zip's storage records; any other global is refused by name before
anything could be resolved or called.
"""
from __future__ import annotations

import math
import os
import pickletools
import re
import zipfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lensd.core.network import LensNetwork
from lensd.errors import DataError
from lensd.io.mapfile import Place, PlaceMap, Preprocessing

DEFAULT_MAX_BYTES = 256 * 2**20  # all tensor storages together, and the zip file itself
MAX_PICKLE_BYTES = 16 * 2**20

_STORAGE_DTYPES: dict[str, str] = {"FloatStorage": "f4", "DoubleStorage": "f8", "LongStorage": "i8"}


class PthError(DataError):
    """A .pth file that is corrupt, not a plain state dict, or asks to run code."""


@dataclass(frozen=True)
class _Global:
    """An allowed pickle global: a token, never the real object."""

    kind: str  # "ordereddict" | "rebuild_tensor" | "storage"
    dtype: str = ""


def _resolve_global(module: str, name: str) -> _Global:
    if (module, name) == ("collections", "OrderedDict"):
        return _Global("ordereddict")
    if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
        return _Global("rebuild_tensor")
    if module == "torch" and name in _STORAGE_DTYPES:
        return _Global("storage", _STORAGE_DTYPES[name])
    hint = " (only float32/float64/int64 storages are supported)" if name.endswith("Storage") else ""
    raise PthError(f"refused pickle global {module}.{name}{hint}")


class _StateDict(dict):
    """Stand-in for OrderedDict (dicts keep order); BUILD state lands in ``attrs``."""

    def __init__(self) -> None:
        super().__init__()
        self.attrs: dict[Any, Any] = {}


@dataclass
class _Storage:
    dtype: np.dtype
    data: np.ndarray  # 1-D, native byte order


@dataclass
class _Archive:
    """The open zip, its record prefix and the byte budget for storages."""

    zf: zipfile.ZipFile
    prefix: str
    byteorder: str
    budget: int  # bytes still allowed for storages read and tensors built
    storages: dict[str, _Storage] = field(default_factory=dict)

    def storage(self, pid: Any) -> _Storage:
        if not (isinstance(pid, tuple) and len(pid) == 5 and isinstance(pid[0], str) and pid[0] == "storage"):
            raise PthError(f"unsupported persistent id {pid!r:.80}")
        _, typ, key, _location, numel = pid
        if not isinstance(typ, _Global) or typ.kind != "storage":
            raise PthError(f"persistent id names a non-storage type {typ!r:.60}")
        if not isinstance(key, str) or not _is_int(numel) or numel < 0:
            raise PthError(f"malformed storage record {pid!r:.80}")
        dtype = np.dtype(self.byteorder + typ.dtype)
        if key in self.storages:
            st = self.storages[key]
            if st.dtype != dtype.newbyteorder("=") or st.data.size != numel:
                raise PthError(f"storage {key!r} is referenced with two different types or sizes")
            return st
        want = numel * dtype.itemsize
        if want > self.budget:
            raise PthError(f"storages exceed the size limit ({want} more bytes, {self.budget} left)")
        raw = _read_member(self.zf, f"{self.prefix}/data/{key}", want + 1)
        if len(raw) != want:
            what = "truncated" if len(raw) < want else "oversized"
            raise PthError(
                f"{what} storage {key!r}: expected {want} bytes ({numel} x {dtype.itemsize}), got {len(raw)}"
            )
        self.budget -= want
        st = _Storage(dtype.newbyteorder("="), np.frombuffer(raw, dtype=dtype).astype(dtype.newbyteorder("=")))
        self.storages[key] = st
        return st


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


_ZIP_METHODS = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)  # torch.save writes stored records


def _read_member(zf: zipfile.ZipFile, name: str, limit: int) -> bytes:
    """At most ``limit`` bytes of a record. Only stored and deflate records are read (a
    bzip2 or LZMA record can expand a few kB into gigabytes before any limit bites), and a
    record whose declared size is over the limit is refused before it is decompressed."""
    try:
        info = zf.getinfo(name)
    except KeyError:
        raise PthError(f"missing zip record {name[:120]!r}") from None
    if info.compress_type not in _ZIP_METHODS:
        raise PthError(f"zip record {name[:120]!r} uses compression method {info.compress_type}; "
                       "only stored or deflate records (what torch.save writes) are read")
    if info.file_size > limit:
        raise PthError(f"zip record {name[:120]!r} declares {info.file_size} bytes, over the {limit}-byte limit")
    with zf.open(info) as f:
        return f.read(limit)


def _rebuild_tensor(args: tuple, archive: _Archive) -> np.ndarray:
    """numpy version of torch._utils._rebuild_tensor_v2: a strided view, copied out."""
    if len(args) not in (6, 7):
        raise PthError(f"_rebuild_tensor_v2 takes 6 or 7 arguments, got {len(args)}")
    storage, offset, size, stride = args[:4]
    if not isinstance(storage, _Storage):
        raise PthError("_rebuild_tensor_v2 called without a storage")
    if not (isinstance(size, tuple) and isinstance(stride, tuple) and len(size) == len(stride)):
        raise PthError(f"malformed tensor size/stride {size!r:.60} / {stride!r:.60}")
    if not all(_is_int(v) and v >= 0 for v in (offset, *size, *stride)):
        raise PthError(
            f"tensor offset/size/stride must be non-negative integers: {offset!r:.40}, {size!r:.60}, {stride!r:.60}"
        )
    count = math.prod(size)
    if count * storage.dtype.itemsize > archive.budget:  # a stride-0 view can be huge
        raise PthError(f"tensor of shape {size} exceeds the size limit ({archive.budget} bytes left)")
    archive.budget -= count * storage.dtype.itemsize
    if count == 0:
        return np.zeros(size, dtype=storage.dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= storage.data.size:
        raise PthError(
            f"tensor of shape {size}, stride {stride}, offset {offset} reads element {last} "
            f"of a {storage.data.size}-element storage"
        )
    item = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage.data[offset:], shape=size, strides=tuple(s * item for s in stride), writeable=False
    )
    return np.array(view, copy=True, order="C")


# Opcodes whose argument is simply the value pushed.
_PUSH_ARG = {
    "BININT", "BININT1", "BININT2", "LONG1", "LONG4", "BINFLOAT", "BINUNICODE", "SHORT_BINUNICODE",
    "BINUNICODE8", "BINBYTES", "SHORT_BINBYTES", "BINBYTES8", "SHORT_BINSTRING", "BINSTRING",
}
_PUSH_CONST = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False}
_MARK = object()
_KEY_TYPES = (str, int, float, bool, bytes, type(None))


def _key(k: Any) -> Any:
    """Dict keys must be scalars: hashing a hostile, deeply nested tuple overflows C's stack."""
    if not isinstance(k, _KEY_TYPES):
        raise PthError(f"refused dict key of type {type(k).__name__}")
    return k


def _interpret(pkl: bytes, archive: _Archive) -> Any:
    """Evaluate a state-dict pickle on a plain value stack. Raises only PthError."""
    stack: list[Any] = []
    marks: list[list[Any]] = []
    memo: dict[int, Any] = {}

    def pop() -> Any:
        if not stack:
            raise PthError("pickle stack underflow")
        v = stack.pop()
        if v is _MARK:
            raise PthError("pickle used a MARK as a value")
        return v

    def pop_mark() -> list[Any]:
        nonlocal stack
        if not marks:
            raise PthError("pickle has no MARK to pop to")
        items, stack = stack, marks.pop()
        return items

    def top(kind: type | tuple[type, ...]) -> Any:
        if not stack or not isinstance(stack[-1], kind):
            raise PthError(f"pickle expected a {getattr(kind, '__name__', kind)} on the stack")
        return stack[-1]

    for op, arg, pos in pickletools.genops(pkl):
        name = op.name
        if name in _PUSH_ARG:
            stack.append(arg)
        elif name in _PUSH_CONST:
            stack.append(_PUSH_CONST[name])
        elif name in ("PROTO", "FRAME"):
            if name == "PROTO" and not 2 <= arg <= 5:
                raise PthError(f"unsupported pickle protocol {arg}")
        elif name == "STOP":
            result = pop()
            if stack or marks:
                raise PthError("pickle stopped with values left on the stack")
            return result
        elif name == "MARK":
            marks.append(stack)
            stack = []
        elif name == "EMPTY_TUPLE":
            stack.append(())
        elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
            n = int(name[-1])
            items = [pop() for _ in range(n)][::-1]
            stack.append(tuple(items))
        elif name == "TUPLE":
            items = pop_mark()  # before touching `stack`: pop_mark rebinds it
            stack.append(tuple(items))
        elif name == "EMPTY_LIST":
            stack.append([])
        elif name == "LIST":
            items = pop_mark()
            stack.append(items)
        elif name == "APPEND":
            v = pop()
            top(list).append(v)
        elif name == "APPENDS":
            items = pop_mark()
            top(list).extend(items)
        elif name == "EMPTY_DICT":
            stack.append({})
        elif name == "DICT":
            items = pop_mark()
            if len(items) % 2:
                raise PthError("DICT with an odd number of items")
            stack.append({_key(k): v for k, v in zip(items[::2], items[1::2])})
        elif name == "SETITEM":
            v, k = pop(), pop()
            top(dict)[_key(k)] = v
        elif name == "SETITEMS":
            items = pop_mark()
            if len(items) % 2:
                raise PthError("SETITEMS with an odd number of items")
            d = top(dict)
            for k, v in zip(items[::2], items[1::2]):
                d[_key(k)] = v
        elif name in ("PUT", "BINPUT", "LONG_BINPUT"):
            if not stack:
                raise PthError("memo PUT on an empty stack")
            memo[arg] = stack[-1]
        elif name == "MEMOIZE":
            if not stack:
                raise PthError("MEMOIZE on an empty stack")
            memo[len(memo)] = stack[-1]
        elif name in ("GET", "BINGET", "LONG_BINGET"):
            if arg not in memo:
                raise PthError(f"pickle refers to memo entry {arg} that was never stored")
            stack.append(memo[arg])
        elif name == "POP":
            pop()
        elif name == "POP_MARK":
            pop_mark()
        elif name == "DUP":
            stack.append(top(object))
        elif name == "GLOBAL":
            module, _, gname = str(arg).partition(" ")
            stack.append(_resolve_global(module, gname))
        elif name == "STACK_GLOBAL":
            gname, module = pop(), pop()
            if not isinstance(module, str) or not isinstance(gname, str):
                raise PthError("STACK_GLOBAL needs two strings")
            stack.append(_resolve_global(module, gname))
        elif name == "BINPERSID":
            stack.append(archive.storage(pop()))
        elif name == "REDUCE":
            args, fn = pop(), pop()
            stack.append(_reduce(fn, args, archive))
        elif name == "BUILD":
            state = pop()
            obj = top(object)
            if not isinstance(obj, _StateDict):
                raise PthError(f"BUILD on a {type(obj).__name__} is not allowed")
            parts = state if isinstance(state, tuple) and len(state) == 2 else (state,)
            for part in parts:
                if part is not None and not isinstance(part, dict):
                    raise PthError("BUILD state for a state dict must be a dict")
                obj.attrs.update(part or {})
        else:
            raise PthError(f"refused pickle opcode {name} at byte {pos}")
    raise PthError("pickle ended without STOP")


def _reduce(fn: Any, args: Any, archive: _Archive) -> Any:
    if not isinstance(fn, _Global):
        raise PthError(f"refused REDUCE on {type(fn).__name__} (not an allowed global)")
    if not isinstance(args, tuple):
        raise PthError("REDUCE arguments must be a tuple")
    if fn.kind == "ordereddict":
        d = _StateDict()
        if args:
            if len(args) != 1 or not isinstance(args[0], list):
                raise PthError("OrderedDict takes no arguments or one list of pairs")
            for pair in args[0]:
                if not (isinstance(pair, (tuple, list)) and len(pair) == 2):
                    raise PthError("OrderedDict items must be pairs")
                d[_key(pair[0])] = pair[1]
        return d
    if fn.kind == "rebuild_tensor":
        return _rebuild_tensor(args, archive)
    raise PthError("refused REDUCE on a storage type (storages come only from persistent ids)")


def _open_archive(zf: zipfile.ZipFile, max_bytes: int) -> tuple[_Archive, bytes]:
    pkls = [n for n in zf.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
    if len(pkls) != 1:
        raise PthError(f"expected exactly one <name>/data.pkl in the zip, found {len(pkls)}")
    prefix = pkls[0][: -len("/data.pkl")]
    byteorder = "<"
    if f"{prefix}/byteorder" in zf.namelist():
        order = _read_member(zf, f"{prefix}/byteorder", 16).strip()
        if order not in (b"little", b"big"):
            raise PthError(f"unknown byteorder record {order!r}")
        byteorder = "<" if order == b"little" else ">"
    pkl = _read_member(zf, pkls[0], MAX_PICKLE_BYTES + 1)
    if len(pkl) > MAX_PICKLE_BYTES:
        raise PthError(f"data.pkl is over {MAX_PICKLE_BYTES} bytes")
    return _Archive(zf, prefix, byteorder, max_bytes), pkl


def read_state_dict(path: str | os.PathLike[str], *, max_bytes: int = DEFAULT_MAX_BYTES) -> dict[str, np.ndarray]:
    """The tensors of a ``torch.save(state_dict)`` file, as numpy arrays; PthError otherwise."""
    name = os.fspath(path)
    try:
        size = os.stat(name).st_size
        if size > max_bytes + MAX_PICKLE_BYTES:
            raise PthError(f"file is {size} bytes, over the size limit")
        with zipfile.ZipFile(name) as zf:
            archive, pkl = _open_archive(zf, max_bytes)
            result = _interpret(pkl, archive)
    except PthError as e:
        raise PthError(f"{name}: {e}") from None
    except (OSError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        raise PthError(f"{name}: cannot read as a torch zip file: {e}") from None
    except Exception as e:  # corrupt input reaching zipfile/zlib/pickletools internals
        raise PthError(f"{name}: corrupt file ({type(e).__name__}: {e})") from None
    if not isinstance(result, dict):
        raise PthError(f"{name}: not a state dict (top-level object is {type(result).__name__})")
    out: dict[str, np.ndarray] = {}
    for k, v in result.items():
        if not isinstance(k, str) or not isinstance(v, np.ndarray):
            raise PthError(f"{name}: state dict entry {k!r:.60} is not a named tensor")
        out[k] = v
    return out


_LENS_KEYS = ("feature_layer.w.weight", "output_layer.w.weight", "feature_layer.thr", "output_layer.thr")


def _preprocessing_for(inputs: int) -> Preprocessing:
    """How the original fed ``inputs`` pixels to the network, inferred from the count.

    100 is the DAVIS128/Speck setup (80x80 ROI, stride 8 centre pixels); any other square
    count (49 = the 7x7 Brisbane-Event frames) was already at input size, so stride 1.
    """
    if inputs == 100:
        return Preprocessing()
    n = math.isqrt(inputs)
    if n * n != inputs:
        raise PthError(f"cannot infer preprocessing for {inputs} inputs (not a square number)")
    return Preprocessing(sensor_size=(n, n), roi_origin=(0, 0), roi_cut=(n - 1, n - 1), stride=1, pixel=(0, 0))


def import_lens_pth(path: str | os.PathLike[str], *, sequence_length: int | None = None) -> PlaceMap:
    """A PlaceMap from an original LENS model.

    The original's inference (sinabs IAF layers) spikes at threshold 1 on the raw weighted
    input of pixel/255 and never reads the trained ``thr`` tensors, so neither does the
    imported map: thresholds are 1, input_scale 1/255, and the trained ones are noted as
    ignored. The chip network is quantised from the float one by :func:`lensd.core.chip.quantize`.
    """
    from lensd.core.chip import quantize  # at call time: lensd.chip grows independently

    name = os.path.basename(os.fspath(path))
    sd = read_state_dict(path)
    missing = [k for k in _LENS_KEYS if k not in sd]
    if missing:
        raise PthError(f"{name}: not a LENS state dict: missing {', '.join(missing)}")
    w_feat = sd["feature_layer.w.weight"]
    w_out = sd["output_layer.w.weight"]
    if w_feat.ndim != 2 or w_out.ndim != 2 or w_out.shape[1] != w_feat.shape[0] or 0 in w_feat.shape + w_out.shape:
        raise PthError(
            f"{name}: inconsistent LENS weights: feature {w_feat.shape}, output {w_out.shape} "
            "(need (F, I) and (P, F))"
        )
    feats, inputs = w_feat.shape
    places = w_out.shape[0]
    for key, want in (("feature_layer.thr", feats), ("output_layer.thr", places)):
        if sd[key].size != want:
            raise PthError(f"{name}: {key} has shape {sd[key].shape}, expected {want} values")
    if not (np.isfinite(w_feat).all() and np.isfinite(w_out).all()):
        raise PthError(f"{name}: weights contain NaN or infinite values")
    network = LensNetwork(
        w_feat=w_feat.astype(np.float32),
        w_out=w_out.astype(np.float32),
        thr_feat=np.ones(feats, np.float32),
        thr_out=np.ones(places, np.float32),
        input_scale=1.0 / 255.0,
    )
    training: dict[str, Any] = {
        "imported_from": name,
        "original": "LENS v0.1.1",
        "trained_thresholds_ignored": True,
    }
    m = re.search(r"_LENS_IN(\d+)_FN(\d+)_DB(\d+)", name)
    if m:
        training["original_name_dims"] = [int(g) for g in m.groups()]
    extra = sorted(set(sd) - set(_LENS_KEYS))
    if extra:
        training["ignored_keys"] = extra
    return PlaceMap(
        network=network,
        chip=quantize(network),
        preprocessing=_preprocessing_for(inputs),
        places=[Place(i) for i in range(places)],
        matching={} if sequence_length is None else {"sequence_length": int(sequence_length)},
        training=training,
        source=f"import:{name}",
    )
