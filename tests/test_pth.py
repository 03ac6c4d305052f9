"""Reading torch .pth state dicts without torch, and refusing pickles that carry code.

Synthetic files are written the way ``torch.save`` writes them: the real :mod:`pickle`
module (protocol 2) with a persistent id per storage, against throwaway ``torch`` /
``torch._utils`` stand-in modules put in ``sys.modules`` only while pickling.
"""
from __future__ import annotations

import collections
import importlib.util
import io
import os
import pickle
import sys
import types
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lensd.io import mapfile as mf
from lensd.io.pth import PthError, import_lens_pth, read_state_dict

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MODELS = DATA / "lens-models"
needs_data = pytest.mark.skipif(not MODELS.is_dir(), reason=f"LENS model files not available ({MODELS} absent)")


# ----- writing synthetic .pth files ---------------------------------------------------


class _Storage:
    def __init__(self, key: str, values: np.ndarray, type_name: str = "FloatStorage") -> None:
        self.key, self.values, self.type_name = key, values, type_name


class _Tensor:
    def __init__(self, storage: _Storage, offset: int, size: tuple, stride: tuple) -> None:
        self.args = (storage, offset, size, stride)

    def __reduce__(self):
        rebuild = sys.modules["torch._utils"]._rebuild_tensor_v2
        return (rebuild, (*self.args, False, collections.OrderedDict()))


def _fake_torch(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*args):  # pragma: no cover - never called, only named
        raise AssertionError("stand-in must not run")

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    for name in ("FloatStorage", "DoubleStorage", "LongStorage", "HalfStorage"):
        cls = type(name, (), {"__module__": "torch"})
        setattr(torch, name, cls)
    torch._utils = utils
    monkeypatch.setitem(sys.modules, "torch", torch)
    monkeypatch.setitem(sys.modules, "torch._utils", utils)
    return torch


def pickle_state_dict(tensors: dict[str, _Tensor], monkeypatch: pytest.MonkeyPatch) -> bytes:
    with monkeypatch.context() as mp:
        torch = _fake_torch(mp)

        class P(pickle.Pickler):
            def persistent_id(self, obj: Any):
                if isinstance(obj, _Storage):
                    return ("storage", getattr(torch, obj.type_name), obj.key, "cpu", obj.values.size)
                return None

        sd = collections.OrderedDict(tensors)
        sd._metadata = collections.OrderedDict({"": {"version": 1}})  # as nn.Module.state_dict does
        buf = io.BytesIO()
        P(buf, protocol=2).dump(sd)
        return buf.getvalue()


def write_pth(
    path: Path, pkl: bytes, storages: list[_Storage], *, name: str = "model", byteorder: str | None = "little"
) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{name}/data.pkl", pkl)
        if byteorder is not None:
            z.writestr(f"{name}/byteorder", byteorder)
        for s in storages:
            dt = s.values.dtype.newbyteorder(">" if byteorder == "big" else "<")
            z.writestr(f"{name}/data/{s.key}", s.values.astype(dt).tobytes())
        z.writestr(f"{name}/version", "3\n")
    return path


def lens_like(tmp_path: Path, monkeypatch, inputs: int = 9, features: int = 12, places: int = 5, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    arrays = {
        "feature_layer.thr": rng.uniform(0, 1, (1, features)),
        "feature_layer.w.weight": rng.normal(0, 1, (features, inputs)),
        "output_layer.thr": rng.uniform(0, 1, (1, places)),
        "output_layer.w.weight": rng.normal(0, 0.1, (places, features)),
    }
    storages, tensors = [], {}
    for i, (k, a) in enumerate(arrays.items()):
        s = _Storage(str(i), a.astype(np.float32).ravel())
        storages.append(s)
        tensors[k] = _Tensor(s, 0, a.shape, (a.shape[1], 1))
    path = tmp_path / f"synthetic_LENS_IN{inputs}_FN{features}_DB{places}.pth"
    return write_pth(path, pickle_state_dict(tensors, monkeypatch), storages)


@pytest.fixture(autouse=True)
def no_torch():
    """The reader must work without torch, and must not drag a torch module in."""
    assert importlib.util.find_spec("torch") is None, "torch must not be installed"
    yield
    assert "torch" not in sys.modules


# ----- the real files -----------------------------------------------------------------


@needs_data
@pytest.mark.parametrize(
    "filename, dims",
    [("sunset2_LENS_IN49_FN63_DB641.pth", (49, 63, 641)), ("example-reference_LENS_IN100_FN200_DB100.pth", (100, 200, 100))],
)
def test_real_files(filename: str, dims: tuple[int, int, int]) -> None:
    inputs, features, places = dims
    sd = read_state_dict(MODELS / filename)
    assert {k: v.shape for k, v in sd.items()} == {
        "feature_layer.thr": (1, features),
        "feature_layer.w.weight": (features, inputs),
        "output_layer.thr": (1, places),
        "output_layer.w.weight": (places, features),
    }
    assert all(v.dtype == np.float32 and np.isfinite(v).all() for v in sd.values())

    m = import_lens_pth(MODELS / filename, sequence_length=4)
    assert m.shape == dims and m.chip.shape == dims
    assert np.array_equal(m.network.w_feat, sd["feature_layer.w.weight"])
    assert np.array_equal(m.network.w_out, sd["output_layer.w.weight"])
    assert (m.network.thr_feat == 1).all() and (m.network.thr_out == 1).all()
    assert m.network.input_scale == pytest.approx(1 / 255)
    assert m.preprocessing.input_shape[0] * m.preprocessing.input_shape[1] == inputs
    assert [p.index for p in m.places] == list(range(places))
    assert m.source == f"import:{filename}" and m.matching == {"sequence_length": 4}
    assert m.training["trained_thresholds_ignored"] is True and m.training["imported_from"] == filename
    back = mf.loads(mf.dumps(m))  # a valid map file
    assert back.map_id == m.map_id


@needs_data
def test_real_preprocessing() -> None:
    brisbane = import_lens_pth(MODELS / "sunset2_LENS_IN49_FN63_DB641.pth").preprocessing
    assert brisbane == mf.Preprocessing(sensor_size=(7, 7), roi_origin=(0, 0), roi_cut=(6, 6), stride=1, pixel=(0, 0))
    hexapod = import_lens_pth(MODELS / "example-reference_LENS_IN100_FN200_DB100.pth").preprocessing
    assert hexapod == mf.Preprocessing()


# ----- synthetic files ----------------------------------------------------------------


def test_synthetic_round_trip(tmp_path: Path, monkeypatch) -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 4)).astype(np.float32)
    shared = rng.normal(size=10).astype(np.float32)
    d = rng.normal(size=5)
    n = np.arange(-3, 3, dtype=np.int64)
    sa, ss, sd_, sn = _Storage("0", a.ravel()), _Storage("1", shared), _Storage("2", d, "DoubleStorage"), _Storage("3", n, "LongStorage")
    tensors = {
        "a": _Tensor(sa, 0, (3, 4), (4, 1)),
        "a_t": _Tensor(sa, 0, (4, 3), (1, 4)),  # transposed view of the same storage
        "tail": _Tensor(ss, 6, (4,), (1,)),  # offset into a shared storage
        "every_other": _Tensor(ss, 1, (3,), (3,)),
        "d": _Tensor(sd_, 0, (5,), (1,)),
        "n": _Tensor(sn, 0, (2, 3), (3, 1)),
        "scalar": _Tensor(ss, 2, (), ()),
        "empty": _Tensor(ss, 0, (0, 3), (3, 1)),
    }
    path = write_pth(tmp_path / "x.pth", pickle_state_dict(tensors, monkeypatch), [sa, ss, sd_, sn])
    out = read_state_dict(path)
    assert list(out) == list(tensors)
    assert np.array_equal(out["a"], a) and out["a"].dtype == np.float32
    assert np.array_equal(out["a_t"], a.T) and out["a_t"].flags.c_contiguous
    assert np.array_equal(out["tail"], shared[6:])
    assert np.array_equal(out["every_other"], shared[1:8:3])
    assert out["d"].dtype == np.float64 and np.array_equal(out["d"], d)
    assert out["n"].dtype == np.int64 and np.array_equal(out["n"], n.reshape(2, 3))
    assert out["scalar"].shape == () and out["scalar"] == shared[2]
    assert out["empty"].shape == (0, 3)


def test_big_endian_and_missing_byteorder(tmp_path: Path, monkeypatch) -> None:
    a = np.arange(6, dtype=np.float32)
    s = _Storage("0", a)
    pkl = pickle_state_dict({"w": _Tensor(s, 0, (2, 3), (3, 1))}, monkeypatch)
    big = read_state_dict(write_pth(tmp_path / "big.pth", pkl, [s], byteorder="big"))
    assert np.array_equal(big["w"], a.reshape(2, 3)) and big["w"].dtype == np.float32
    old = read_state_dict(write_pth(tmp_path / "old.pth", pkl, [s], byteorder=None))
    assert np.array_equal(old["w"], a.reshape(2, 3))


def test_import_synthetic_lens(tmp_path: Path, monkeypatch) -> None:
    m = import_lens_pth(lens_like(tmp_path, monkeypatch))
    assert m.shape == (9, 12, 5)
    assert m.network.w_feat.dtype == np.float32 and m.network.thr_out.shape == (5,)
    assert m.chip.w_feat.dtype == np.int8 and m.chip.thr_out.dtype == np.int16
    assert m.preprocessing == mf.Preprocessing(sensor_size=(3, 3), roi_origin=(0, 0), roi_cut=(2, 2), stride=1, pixel=(0, 0))
    assert m.matching == {} and m.source == "import:synthetic_LENS_IN9_FN12_DB5.pth"
    assert m.training["original_name_dims"] == [9, 12, 5]
    mf.validate(m)


def test_import_refuses_non_lens(tmp_path: Path, monkeypatch) -> None:
    s = _Storage("0", np.zeros(4, np.float32))
    path = write_pth(tmp_path / "other.pth", pickle_state_dict({"fc.weight": _Tensor(s, 0, (2, 2), (2, 1))}, monkeypatch), [s])
    with pytest.raises(PthError, match="missing feature_layer.w.weight"):
        import_lens_pth(path)
    with pytest.raises(PthError, match="not a square number"):
        import_lens_pth(lens_like(tmp_path, monkeypatch, inputs=10))


# ----- refusing code ------------------------------------------------------------------


class _Evil:
    def __init__(self, fn, *args) -> None:
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


@pytest.mark.parametrize(
    "payload, refused",
    [
        (lambda marker: _Evil(os.system, f"touch {marker}"), "posix.system"),
        (lambda marker: _Evil(exec, f"open({str(marker)!r}, 'w').close()"), "__builtin__.exec"),  # protocol 2 spells builtins so
        (lambda marker: _Evil(eval, f"open({str(marker)!r}, 'w')"), "__builtin__.eval"),
        (lambda marker: _Evil(Path.touch, Path(marker)), "__builtin__.getattr"),  # method: getattr(cls, name)
    ],
)
def test_code_execution_refused(tmp_path: Path, payload, refused: str) -> None:
    marker = tmp_path / "pwned"
    for obj in (payload(marker), collections.OrderedDict(w=payload(marker))):  # top level and nested
        pkl = pickle.dumps(obj, protocol=2)
        path = write_pth(tmp_path / "evil.pth", pkl, [])
        with pytest.raises(PthError, match="refused pickle global") as info:
            read_state_dict(path)
        assert refused in str(info.value)
        with pytest.raises(PthError):
            import_lens_pth(path)
        assert not marker.exists()


def test_other_globals_and_opcodes_refused(tmp_path: Path) -> None:
    cases = {
        b"\x80\x02ctorch._utils\n_rebuild_parameter\nq\x00.": "torch._utils._rebuild_parameter",
        b"\x80\x02ctorch\nHalfStorage\nq\x00.": "only float32/float64/int64",
        b"\x80\x02cnumpy.core.multiarray\n_reconstruct\n.": "numpy.core.multiarray._reconstruct",
        b"\x80\x04\x95\x10\x00\x00\x00\x00\x00\x00\x00\x8c\x02os\x94\x8c\x06system\x94\x93.": "os.system",  # STACK_GLOBAL
        b"\x80\x02ccollections\nOrderedDict\n)\x81.": "NEWOBJ",
        b"(X\x02\x00\x00\x00lsios\nsystem\n.": "refused pickle opcode INST",
        b"\x80\x02ccollections\nOrderedDict\n}\x85R.": "OrderedDict takes no arguments",
        b"\x80\x02ccollections\nOrderedDict\n)R)R.": "refused REDUCE on _StateDict",
        b"\x80\x02X\x01\x00\x00\x00x)R.": "refused REDUCE on str",
        b"\x80\x02ccollections\nOrderedDict\n)R)b.": "BUILD state",
        b"\x80\x02)X\x01\x00\x00\x00ab.": "BUILD on a tuple",
        b"\x80\x02(X\x07\x00\x00\x00storageX\x01\x00\x00\x00xX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x01tQ.": "non-storage type",
        b"\x80\x02Q.": "stack underflow",
        b"\x80\x02(X\x01\x00\x00\x00aX\x01\x00\x00\x00bttq\x00.": "no MARK",
        b"\x80\x02h\x05.": "memo entry 5",
        b"\x80\x02N": "corrupt file",  # no STOP
        b"\x80\x02NN.": "values left on the stack",
        b"\x80\x02K\x01.": "not a state dict",
        b"\x80\x06N.": "unsupported pickle protocol 6",
    }
    for pkl, words in cases.items():
        with pytest.raises(PthError) as info:
            read_state_dict(write_pth(tmp_path / "g.pth", pkl, []))
        assert words in str(info.value), (pkl, str(info.value))


def test_unhashable_or_deep_keys_refused(tmp_path: Path) -> None:
    deep = b"\x80\x02}" + b")" + b"\x85" * 50_000 + b"Ns."  # dict[(((...),),)] = None
    with pytest.raises(PthError, match="dict key"):
        read_state_dict(write_pth(tmp_path / "k.pth", deep, []))


# ----- corrupt files ------------------------------------------------------------------


def test_corrupt_zip_and_missing_file(tmp_path: Path, monkeypatch) -> None:
    good = lens_like(tmp_path, monkeypatch).read_bytes()
    bad = tmp_path / "bad.pth"
    for blob in (b"", b"not a zip at all", good[: len(good) // 2], good[:-30], b"PK\x03\x04" + b"\0" * 100):
        bad.write_bytes(blob)
        with pytest.raises(PthError):
            read_state_dict(bad)
    with pytest.raises(PthError, match="nope.pth"):
        read_state_dict(tmp_path / "nope.pth")
    with pytest.raises(PthError, match="data.pkl"):
        read_state_dict(write_pth(tmp_path / "e.pth", b"", [], name="a/b"))


def test_truncated_and_missing_storage(tmp_path: Path, monkeypatch) -> None:
    s = _Storage("0", np.arange(12, dtype=np.float32))
    pkl = pickle_state_dict({"w": _Tensor(s, 0, (3, 4), (4, 1))}, monkeypatch)
    short = _Storage("0", np.arange(11, dtype=np.float32))
    with pytest.raises(PthError, match="truncated storage '0': expected 48 bytes"):
        read_state_dict(write_pth(tmp_path / "t.pth", pkl, [short]))
    with pytest.raises(PthError, match="missing zip record 'model/data/0'"):
        read_state_dict(write_pth(tmp_path / "m.pth", pkl, []))


def test_view_outside_storage_and_size_limit(tmp_path: Path, monkeypatch) -> None:
    s = _Storage("0", np.arange(12, dtype=np.float32))
    over = pickle_state_dict({"w": _Tensor(s, 2, (3, 4), (4, 1))}, monkeypatch)
    with pytest.raises(PthError, match="reads element 13 of a 12-element storage"):
        read_state_dict(write_pth(tmp_path / "o.pth", over, [s]))
    ok = pickle_state_dict({"w": _Tensor(s, 0, (3, 4), (4, 1))}, monkeypatch)
    path = write_pth(tmp_path / "ok.pth", ok, [s])
    with pytest.raises(PthError, match="size limit"):
        read_state_dict(path, max_bytes=40)
    bomb = pickle_state_dict({"w": _Tensor(s, 0, (10**6, 10**6), (0, 0))}, monkeypatch)  # stride-0 blow-up
    with pytest.raises(PthError, match="size limit"):
        read_state_dict(write_pth(tmp_path / "b.pth", bomb, [s]))


# ----- fuzzing ------------------------------------------------------------------------

FUZZ = settings(max_examples=120, deadline=1000, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def good_parts(tmp_path_factory) -> tuple[bytes, bytes]:
    """(zip bytes, data.pkl bytes) of a small valid LENS-like file."""
    mp = pytest.MonkeyPatch()
    try:
        path = lens_like(tmp_path_factory.mktemp("pth"), mp)
    finally:
        mp.undo()
    with zipfile.ZipFile(path) as z:
        return path.read_bytes(), z.read("model/data.pkl")


def _read_or_error(path: Path) -> None:
    try:
        out = read_state_dict(path)
    except PthError:
        return
    assert isinstance(out, dict)


edits = st.lists(st.tuples(st.integers(0, 2**31), st.integers(0, 255), st.sampled_from(["set", "insert", "delete"])), min_size=1, max_size=4)


def _apply(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for pos, val, op in ops:
        i = pos % (len(b) + 1)
        if op == "set" and i < len(b):
            b[i] = val
        elif op == "insert":
            b[i:i] = bytes([val])
        elif op == "delete":
            del b[i : i + 1 + val % 4]
    return bytes(b)


@FUZZ
@given(edits)
def test_fuzz_pickle(tmp_path: Path, good_parts, ops) -> None:
    _, pkl = good_parts
    s = [_Storage(str(i), np.zeros(n, np.float32)) for i, n in enumerate((12, 108, 5, 60))]
    _read_or_error(write_pth(tmp_path / "f.pth", _apply(pkl, ops), s))


@FUZZ
@given(edits, st.booleans())
def test_fuzz_zip(tmp_path: Path, good_parts, ops, truncate: bool) -> None:
    blob, _ = good_parts
    blob = _apply(blob, ops)
    if truncate:
        blob = blob[: ops[0][0] % (len(blob) + 1)]
    path = tmp_path / "z.pth"
    path.write_bytes(blob)
    _read_or_error(path)


@pytest.mark.parametrize("method", [zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA])
def test_bzip2_and_lzma_records_are_refused_before_decompressing(tmp_path, monkeypatch, method):
    """A few kB of bzip2/LZMA can expand to gigabytes: such records are not read at all."""
    good = lens_like(tmp_path, monkeypatch)
    bomb = tmp_path / "bomb.pth"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(bomb, "w", compression=method) as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename.endswith("/data.pkl"):
                data += b"\0" * (64 << 20)  # 64 MB of nothing behind the pickle
            dst.writestr(info.filename, data)
    assert bomb.stat().st_size < 2 << 20
    with pytest.raises(PthError, match="compression method .* only stored or deflate"):
        read_state_dict(bomb)
    import_lens_pth(good)  # the same content, stored, is fine


def test_a_record_declaring_more_than_its_tensor_is_refused_unread(tmp_path, monkeypatch):
    good = lens_like(tmp_path, monkeypatch)
    big = tmp_path / "big.pth"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(big, "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            data = src.read(info)
            dst.writestr(info.filename, data + b"\0" * (32 << 20) if info.filename.endswith("/data/0") else data)
    with pytest.raises(PthError, match="declares 335544.. bytes, over the"):
        read_state_dict(big)
