"""Events: representation, files, and the Speck DVS front end."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lensd.core.events import EVENT_DTYPE, EventError, concatenate, iter_chunks, make_events, slice_time, validate
from lensd.core.frontend import (
    FrontEnd,
    HotPixelTracker,
    count_frames_full,
    crop_roi,
    filter_hot_pixels,
    input_index,
    merge_polarity,
    select_stride,
)
from lensd.io.eventfiles import read_events, write_events_csv, write_events_npz
from lensd.io.mapfile import Preprocessing


def random_events(n: int, seed: int = 0, size=(128, 128), t_max: int = 2_000_000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_events(
        rng.integers(0, t_max, n), rng.integers(0, size[0], n), rng.integers(0, size[1], n), rng.integers(0, 2, n)
    )


# ----------------------------------------------------------------------------- basics


def test_make_events_sorts_stably_and_converts():
    ev = make_events([5, 1, 5, 0], [1, 2, 3, 4], [0, 0, 0, 0], [True, False, True, False])
    assert ev.dtype == EVENT_DTYPE
    assert ev["t"].tolist() == [0, 1, 5, 5]
    assert ev["x"].tolist() == [4, 2, 1, 3]  # the two t=5 events keep their order
    assert ev["p"].tolist() == [0, 0, 1, 1]


def test_make_events_accepts_signed_polarity():
    ev = make_events([0, 1], [0, 0], [0, 0], [-1, 1])
    assert ev["p"].tolist() == [0, 1]


@pytest.mark.parametrize(
    "cols, reason",
    [
        (([-1], [0], [0], [0]), "negative time"),
        (([0], [-3], [0], [0]), "negative x"),
        (([0], [0], [70000], [0]), "beyond"),
        (([0], [0], [0], [2]), "polarity"),
        (([0, 1], [0], [0], [0]), "different lengths"),
        (([0.5], [0.5], [0], [0]), "integer"),
    ],
)
def test_make_events_rejects(cols, reason):
    with pytest.raises(EventError, match=reason):
        make_events(*cols)


def test_make_events_sensor_bounds():
    make_events([0], [127], [127], [0], sensor_size=(128, 128))
    with pytest.raises(EventError, match="beyond sensor x-size 128"):
        make_events([0], [128], [0], [0], sensor_size=(128, 128))


def test_validate():
    ev = random_events(100)
    assert validate(ev) is ev
    with pytest.raises(EventError, match="not sorted"):
        validate(ev[::-1].copy())
    with pytest.raises(EventError, match="EVENT_DTYPE"):
        validate(np.zeros(3))
    with pytest.raises(EventError, match="beyond sensor"):
        validate(ev, sensor_size=(10, 10))


def test_slice_time_half_open():
    ev = make_events(np.arange(10) * 10, np.zeros(10), np.zeros(10), np.zeros(10))
    assert slice_time(ev, 20, 50)["t"].tolist() == [20, 30, 40]
    assert slice_time(ev, 21, 21).size == 0
    assert slice_time(ev, -5, 1000).size == 10


def test_concatenate_merges_sorted():
    a = make_events([0, 10, 20], [1, 1, 1], [0, 0, 0], [0, 0, 0])
    b = make_events([5, 10, 30], [2, 2, 2], [0, 0, 0], [0, 0, 0])
    ev = concatenate(a, b)
    assert ev["t"].tolist() == [0, 5, 10, 10, 20, 30]
    assert ev["x"].tolist() == [1, 2, 1, 2, 1, 2]  # ties: argument order
    assert concatenate().size == 0


def test_iter_chunks_partition():
    ev = random_events(1000, t_max=1_000_000)
    chunks = list(iter_chunks(ev, 100_000, t0=0))
    assert len(chunks) == 10
    assert sum(c.size for c in chunks) == ev.size
    for k, c in enumerate(chunks):
        assert np.all((c["t"] >= k * 100_000) & (c["t"] < (k + 1) * 100_000))


# ----------------------------------------------------------------------------- files


def test_npz_roundtrip(tmp_path):
    ev = random_events(5000)
    write_events_npz(tmp_path / "e.npz", ev)
    back = read_events(tmp_path / "e.npz", sensor_size=(128, 128))
    assert back.dtype == EVENT_DTYPE and np.array_equal(back, ev)
    assert not list(tmp_path.glob(".*tmp"))  # the temp file was renamed away


def test_npz_separate_keys(tmp_path):
    ev = random_events(50)
    np.savez(tmp_path / "e.npz", ts=ev["t"], x=ev["x"].astype(np.int32), y=ev["y"], p=ev["p"].astype(bool))
    assert np.array_equal(read_events(tmp_path / "e.npz"), ev)


def test_csv_roundtrip_with_and_without_header(tmp_path):
    ev = random_events(300)
    write_events_csv(tmp_path / "a.csv", ev)
    assert (tmp_path / "a.csv").read_text().startswith("t,x,y,p\n")
    assert np.array_equal(read_events(tmp_path / "a.csv"), ev)
    write_events_csv(tmp_path / "b.csv", ev, header=False)
    assert np.array_equal(read_events(tmp_path / "b.csv"), ev)


def test_csv_header_any_order(tmp_path):
    (tmp_path / "e.csv").write_text("x,y,timestamp,polarity\n3,4,100,1\n5,6,50,0\n")
    ev = read_events(tmp_path / "e.csv")
    assert ev["t"].tolist() == [50, 100] and ev["x"].tolist() == [5, 3] and ev["p"].tolist() == [0, 1]


def test_tonic_style_npy(tmp_path):
    # tonic's DVS dtype: x, y, t, p, in that field order, int64 and bool.
    tonic = np.dtype([("x", "<i8"), ("y", "<i8"), ("t", "<i8"), ("p", "?")])
    a = np.zeros(4, dtype=tonic)
    a["x"], a["y"], a["t"], a["p"] = [1, 2, 3, 4], [5, 6, 7, 8], [30, 10, 20, 40], [True, False, True, False]
    np.save(tmp_path / "tonic.npy", a)
    ev = read_events(tmp_path / "tonic.npy")
    assert ev["t"].tolist() == [10, 20, 30, 40]  # out of order -> sorted
    assert ev["x"].tolist() == [2, 3, 1, 4]
    assert ev["p"].tolist() == [0, 1, 1, 0]


def test_npy_float_seconds_and_ts_alias(tmp_path):
    a = np.zeros(2, dtype=[("ts", "<f8"), ("x", "<u1"), ("y", "<u1"), ("polarity", "<i1")])
    a["ts"] = [0.5, 1.25]
    a["polarity"] = [-1, 1]
    np.save(tmp_path / "f.npy", a)
    ev = read_events(tmp_path / "f.npy")
    assert ev["t"].tolist() == [500_000, 1_250_000] and ev["p"].tolist() == [0, 1]


@pytest.mark.parametrize(
    "writer, reason",
    [
        (lambda p: np.save(p, np.zeros((3, 4))), "structured"),
        (lambda p: np.save(p, np.zeros(3, dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2")])), "missing field 'p'"),
        (lambda p: np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True), "not a plain"),
        (lambda p: p.write_bytes(b"\x93NUMPY garbage"), "npy"),
    ],
)
def test_npy_errors(tmp_path, writer, reason):
    path = tmp_path / "bad.npy"
    writer(path)
    with pytest.raises(EventError, match=reason) as e:
        read_events(path)
    assert str(path) in str(e.value)


def test_npz_truncated_and_corrupt(tmp_path):
    ev = random_events(20000)
    good = tmp_path / "good.npz"
    write_events_npz(good, ev)
    data = good.read_bytes()
    for name, blob in [("trunc.npz", data[: len(data) // 2]), ("junk.npz", b"PK\x03\x04" + b"\0" * 100)]:
        (tmp_path / name).write_bytes(blob)
        with pytest.raises(EventError, match="truncated or corrupt") as e:
            read_events(tmp_path / name)
        assert name in str(e.value)
    # a damaged byte inside the compressed stream
    bad = bytearray(data)
    bad[len(bad) // 3] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(bad))
    with pytest.raises(EventError):
        read_events(tmp_path / "flip.npz")


def test_npz_missing_keys(tmp_path):
    np.savez(tmp_path / "k.npz", t=np.arange(3), x=np.arange(3))
    with pytest.raises(EventError, match="no 'events' array and no 'y'"):
        read_events(tmp_path / "k.npz")


@pytest.mark.parametrize(
    "text, reason",
    [
        ("t,x,y,p\n1,2,3,1\n2,2,oops,0\n", "line 3: not an integer: 'oops'"),
        ("t,x,y,p\n1,2,3,1\n2,2,3\n", "line 3: expected 4 integer columns, got 3"),
        ("1,2,3,1\n-5,2,3,1\n", "negative time"),
        ("t,x,p\n1,2,3\n", "header has no 'y' column"),
        ("t,x,y,p\n1,200,3,1\n", "beyond sensor x-size 128"),
    ],
)
def test_csv_errors(tmp_path, text, reason):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(EventError, match=reason) as e:
        read_events(path, sensor_size=(128, 128))
    assert str(path) in str(e.value)


def test_reader_dispatch_errors(tmp_path):
    with pytest.raises(EventError, match="unknown event file type"):
        read_events(tmp_path / "e.txt")
    with pytest.raises(EventError, match="no such file"):
        read_events(tmp_path / "missing.npz")


def test_aedat4_without_package(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_aedat(name, *a, **k):
        if name == "aedat":
            raise ImportError("no aedat")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_aedat)
    (tmp_path / "r.aedat4").write_bytes(b"#!AER-DAT4.0\r\n")
    with pytest.raises(EventError, match=r"needs the 'aedat' package: pip install lensd\[aedat\]"):
        read_events(tmp_path / "r.aedat4")


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10**12), st.integers(0, 127), st.integers(0, 127), st.integers(0, 1)), max_size=40))
def test_csv_npz_roundtrip_property(tmp_path_factory, rows):
    d = tmp_path_factory.mktemp("rt")
    cols = list(zip(*rows)) if rows else [[], [], [], []]
    ev = make_events(*[np.asarray(c, dtype=np.int64) for c in cols])
    write_events_csv(d / "e.csv", ev)
    write_events_npz(d / "e.npz", ev)
    assert np.array_equal(read_events(d / "e.csv"), ev)
    assert np.array_equal(read_events(d / "e.npz"), ev)


# ----------------------------------------------------------------------------- front end


def grid_events(size=(128, 128), t: int = 0) -> np.ndarray:
    """One event at every sensor pixel."""
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w]
    n = w * h
    return make_events(np.full(n, t), xx.ravel(), yy.ravel(), np.ones(n))


def test_roi_inclusive_cut():
    xs = [22, 23, 102, 103, 50, 50, 50]
    ys = [10, 10, 10, 10, 0, 79, 80]
    ev = make_events(np.arange(7), xs, ys, np.zeros(7))
    out = crop_roi(ev, (23, 0), (102, 79))
    assert list(zip(out["x"].tolist(), out["y"].tolist())) == [(0, 10), (79, 10), (27, 0), (27, 79)]


def test_lens_selection_keeps_pixel_3_3_of_each_block():
    fe = FrontEnd.from_preprocessing(Preprocessing())
    assert fe.input_shape == (10, 10) and fe.n_inputs == 100
    t, idx = fe(grid_events())
    assert t.dtype == np.int64 and idx.size == 100
    assert sorted(idx.tolist()) == list(range(100))
    lut = fe.lookup_table()
    ys, xs = np.nonzero(lut >= 0)
    assert set(xs.tolist()) == {23 + 8 * i + 3 for i in range(10)}
    assert set(ys.tolist()) == {8 * j + 3 for j in range(10)}
    # row-major orientation: input (x_sel, y_sel) = (i, j) -> j * 10 + i
    assert lut[8 * 2 + 3, 23 + 8 * 7 + 3] == 2 * 10 + 7
    assert lut[3, 23 + 3] == 0 and lut[79 - 4, 102 - 4] == 99


def test_selection_pixel_parameter():
    fe = FrontEnd(pixel=(0, 7))
    ys, xs = np.nonzero(fe.lookup_table() >= 0)
    assert set((xs - 23) % 8) == {0} and set(ys % 8) == {7}


def test_fused_chain_equals_stage_by_stage():
    rng = np.random.default_rng(3)
    ev = random_events(50_000, seed=1)
    hot = make_events(rng.integers(0, 2_000_000, 5000), np.full(5000, 26), np.full(5000, 3), np.zeros(5000))
    ev = concatenate(ev, hot)
    p = Preprocessing(hot_pixel_hz=200.0)
    fe = FrontEnd.from_preprocessing(p)
    t, idx = fe(ev)
    staged, mask = filter_hot_pixels(ev, p.sensor_size, p.hot_pixel_hz)
    assert mask[3, 26] and mask.sum() == 1
    staged = select_stride(crop_roi(merge_polarity(staged), p.roi_origin, p.roi_cut), p.stride, p.pixel, roi_size=p.roi_size)
    assert np.array_equal(t, staged["t"])
    assert np.array_equal(idx, input_index(staged, fe.input_shape[0]))
    assert 0 not in idx  # the hot pixel (26, 3) is input 0 and was muted


def test_hot_pixel_muted_and_mask():
    ev = grid_events()
    hot = make_events(np.arange(1000) * 1000, np.full(1000, 26), np.full(1000, 3), np.ones(1000))
    ev = concatenate(ev, hot)
    t, idx = FrontEnd(hot_pixel_hz=None)(ev)
    assert np.count_nonzero(idx == 0) == 1001
    fe = FrontEnd(hot_pixel_hz=100.0)
    t, idx = fe(ev)
    assert 0 not in idx and idx.size == 99
    mask = fe.hot_mask(ev)
    assert mask.shape == (128, 128) and mask[3, 26] and mask.sum() == 1


def test_hot_pixel_tracker_across_chunks():
    tracker = HotPixelTracker((128, 128), max_hz=100.0, tau_us=500_000)
    fe = FrontEnd(hot_pixel_hz=100.0)
    muted_later = []
    for k in range(20):  # 20 chunks of 100 ms; pixel (26, 3) at 2 kHz, the rest quiet
        t0 = k * 100_000
        chunk = concatenate(
            make_events(t0 + np.arange(200) * 500, np.full(200, 26), np.full(200, 3), np.zeros(200)),
            make_events([t0 + 7], [26 + 8], [3], [0]),
        )
        mask = tracker.update(chunk, t_end=t0 + 100_000)
        _, idx = fe(chunk, hot_mask=mask)
        muted_later.append(0 not in idx)
        assert 1 in idx  # the quiet neighbour is never muted
    assert all(muted_later[3:])


def test_frames_counts():
    # input 0 is sensor (26, 3); input 11 is (23+8+3, 8+3) = (34, 11)
    t = [0, 10, 999_999, 1_000_000, 2_500_000, 2_600_000, 5_000_000]
    x = [26, 26, 34, 26, 34, 27, 26]
    y = [3, 3, 11, 3, 11, 3, 3]
    ev = make_events(t, x, y, [0, 1, 0, 1, 0, 1, 0])
    fe = FrontEnd()
    fr = fe.frames(ev, 1_000_000, t0=0, n_bins=3)
    assert fr.shape == (3, 10, 10)
    assert fr[0, 0, 0] == 2 and fr[0, 1, 1] == 1 and fr[1, 0, 0] == 1 and fr[2, 1, 1] == 1
    assert fr.sum() == 5  # (27, 3) is not a selected pixel; t=5 s is past n_bins
    assert fe.frames(ev, 1_000_000, t0=0).shape == (6, 10, 10)
    assert fe.frames(ev, 1_000_000, t0=0).reshape(6, -1)[:, 0].tolist() == [2, 1, 0, 0, 0, 1]


def test_count_frames_full():
    ev = make_events([0, 1, 2_000_001], [0, 127, 5], [0, 127, 6], [0, 1, 1])
    fr = count_frames_full(ev, (128, 128), 1_000_000, t0=0)
    assert fr.shape == (3, 128, 128) and fr.dtype == np.int32
    assert fr[0, 0, 0] == 1 and fr[0, 127, 127] == 1 and fr[2, 6, 5] == 1 and fr.sum() == 3


def test_frontend_rejects_off_sensor_and_bad_config():
    with pytest.raises(EventError):
        FrontEnd(sensor_size=(64, 64), roi_origin=(0, 0), roi_cut=(63, 63))(grid_events())
    with pytest.raises(ValueError):
        FrontEnd(roi_cut=(130, 79))
    with pytest.raises(ValueError):
        FrontEnd(pixel=(8, 0))


def test_stride_one_identity():
    fe = FrontEnd(sensor_size=(7, 7), roi_origin=(0, 0), roi_cut=(6, 6), stride=1, pixel=(0, 0))
    ev = grid_events((7, 7))
    t, idx = fe(ev)
    assert sorted(idx.tolist()) == list(range(49))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2000), st.integers(0, 2**16))
def test_frames_sum_matches_selected(n, seed):
    ev = random_events(n, seed=seed)
    fe = FrontEnd()
    t, idx = fe(ev)
    fr = fe.frames(ev, 500_000, t0=0, n_bins=4)
    assert fr.sum() == idx.size
    assert np.all((idx >= 0) & (idx < 100))


# ----------------------------------------------------------------------------- streamed readers


def _npy(header: str, data: bytes = b"") -> bytes:
    hb = header.encode("latin1")
    return b"\x93NUMPY\x01\x00" + len(hb).to_bytes(2, "little") + hb + data


@pytest.mark.parametrize(
    "blob, reason",
    [
        (_npy("{'descr': [('t', '<i8'), ('x', '<u2'), ('y', '<u2'), ('p', '|u1')], 'fortran_order': False, "
              "'shape': (1099511627776,), }\n", b"\0" * 13), "truncated: the header says 1099511627776 records"),
        (_npy("{'descr': '<i8', 'shape': (3,"), "malformed .npy header"),
        (_npy("{'descr': '<i8', 'fortran_order': False, 'shape': (" + "(" * 500 + "),}"), "malformed .npy header"),
        (_npy("{'descr': 'not a dtype', 'fortran_order': False, 'shape': (1,), }"), "unusable dtype"),
        (_npy("{'descr': '<i8', 'fortran_order': False, 'shape': (-4,), }"), "malformed .npy shape"),
        (_npy("['descr', 'fortran_order', 'shape']"), "need descr, fortran_order, shape"),
        (b"\x93NUMPY\x01\x00\xff\xff" + b" " * 10, "truncated .npy header"),
        (b"\x93NUMPY\x02\x00\xff\xff\xff\x7f", "at most 65536 accepted"),
        (_npy("{'descr': [('t', '<i8', (3,)), ('x', '<u2'), ('y', '<u2'), ('p', '|u1')], 'fortran_order': False, "
              "'shape': (0,), }"), "numeric scalar"),
    ],
)
def test_npy_headers_are_checked_before_anything_is_allocated(tmp_path, blob, reason):
    path = tmp_path / "h.npy"
    path.write_bytes(blob)
    with pytest.raises(EventError, match=reason) as e:
        read_events(path)
    assert str(path) in str(e.value) and len(str(e.value)) < 600


def test_npz_members_must_be_stored_or_deflate_and_fit_the_file(tmp_path):
    import io
    import zipfile

    ev = random_events(100)
    buf = io.BytesIO()
    np.save(buf, ev)
    for method, ok in ((zipfile.ZIP_STORED, True), (zipfile.ZIP_DEFLATED, True), (zipfile.ZIP_BZIP2, False),
                       (zipfile.ZIP_LZMA, False)):
        path = tmp_path / f"m{method}.npz"
        with zipfile.ZipFile(path, "w", compression=method) as z:
            z.writestr("events.npy", buf.getvalue())
        if ok:
            assert np.array_equal(read_events(path), ev)
        else:
            with pytest.raises(EventError, match="compression method"):
                read_events(path)


def test_csv_lines_are_bounded(tmp_path):
    from lensd.io.eventfiles import MAX_CSV_LINE

    path = tmp_path / "long.csv"
    path.write_text("t,x,y,p\n1,2,3," + "1" * (MAX_CSV_LINE + 10) + "\n")
    with pytest.raises(EventError, match="line 2 is longer than"):
        read_events(path)
    (tmp_path / "ov.csv").write_text("t,x,y,p\n1,2,3,1\n99999999999999999999999,2,3,1\n")
    with pytest.raises(EventError, match="line 3: integer out of range"):
        read_events(tmp_path / "ov.csv")


def test_only_regular_files_are_read(tmp_path):
    import os

    fifo = tmp_path / "pipe.npy"
    os.mkfifo(fifo)
    with pytest.raises(EventError, match="not a regular file"):
        read_events(fifo)


@pytest.mark.parametrize("fmt", ["npy", "npz", "csv"])
def test_streamed_chunks_equal_the_whole_file_sorted(tmp_path, fmt):
    from lensd.io.eventfiles import open_events, write_events_npy

    ev = random_events(3000, seed=4)
    # a file slightly out of order (as merged USB packets are): neighbours swapped
    jitter = ev.copy()
    jitter["t"] = jitter["t"] + np.random.default_rng(1).integers(0, 3000, len(ev))
    raw = jitter  # file order = as generated, i.e. locally out of order
    path = tmp_path / f"e.{fmt}"
    if fmt == "npy":
        np.save(path, raw)
    elif fmt == "npz":
        np.savez_compressed(path, events=raw)
    else:
        cols = np.column_stack([raw["t"], raw["x"], raw["y"], raw["p"]]).astype(np.int64)
        np.savetxt(path, cols, fmt="%d", delimiter=",", header="t,x,y,p", comments="")
    f = open_events(path, chunk_events=128)
    streamed = np.concatenate(list(f.chunks()))
    whole = read_events(path)
    assert np.array_equal(streamed, whole) and is_sorted_fields(streamed)
    info = f.scan()
    assert info.n_events == len(ev) and info.t_first == int(whole["t"][0]) and info.t_last == int(whole["t"][-1])
    assert info.extent == (int(whole["x"].max()) + 1, int(whole["y"].max()) + 1)
    write_events_npy(tmp_path / "w.npy", f.chunks(), n=len(whole))
    assert np.array_equal(read_events(tmp_path / "w.npy"), whole)


def is_sorted_fields(ev):
    return bool(np.all(np.diff(ev["t"]) >= 0))


def test_a_file_far_out_of_order_cannot_stream_but_still_reads(tmp_path):
    from lensd.core.events import EventOrderError
    from lensd.io.eventfiles import open_events

    ev = random_events(2000, seed=2)
    np.save(tmp_path / "rev.npy", ev[::-1].copy())
    with pytest.raises(EventOrderError, match="out of time order"):
        open_events(tmp_path / "rev.npy", chunk_events=100).scan()
    assert np.array_equal(read_events(tmp_path / "rev.npy")["t"], ev["t"])  # sorted in memory


def test_a_defect_deep_in_a_file_names_the_record(tmp_path):
    from lensd.io.eventfiles import open_events

    ev = random_events(1000, seed=3)
    bad = ev.astype([("t", "<i8"), ("x", "<i4"), ("y", "<u2"), ("p", "u1")])
    bad["x"][700] = -5
    np.save(tmp_path / "deep.npy", bad)
    f = open_events(tmp_path / "deep.npy", chunk_events=256)  # the header is fine
    with pytest.raises(EventError, match=r"records from 512\): negative x"):
        f.scan()


def test_a_float_time_too_large_to_scale_is_refused_without_a_numpy_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning (overflow) would fail the test
        with pytest.raises(EventError, match="time out of range"):
            make_events(np.array([0.0, 1e305]), [0, 1], [0, 0], [1, 1])

