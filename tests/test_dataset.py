"""Frame directories, CSV order, pixel selection and ground-truth files."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lensd.io.dataset import DatasetError, frame_files, load_frames, load_ground_truth, select_pixels
from lensd.io.frames import write_png_gray


def _write(d: Path, names, shape=(7, 7), seed=0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    d.mkdir(parents=True, exist_ok=True)
    out = {}
    for n in names:
        img = rng.integers(0, 256, shape).astype(np.uint8)
        write_png_gray(d / n, img)
        out[n] = img
    return out


# ----- frame_files --------------------------------------------------------------------------


def test_frame_files_name_order_without_csv(tmp_path):
    _write(tmp_path, ["b.png", "a.png", "c.png"])
    (tmp_path / "notes.txt").write_text("not a frame")
    assert [p.name for p in frame_files(tmp_path)] == ["a.png", "b.png", "c.png"]


def test_frame_files_csv_order(tmp_path):
    _write(tmp_path / "f", ["images_00000.png", "images_00001.png", "images_00002.png"])
    csv = tmp_path / "order.csv"
    csv.write_text("Image_name,index\nimages_00002.png,0\nimages_00000.png,1\nimages_00001.png,2\n")
    got = [p.name for p in frame_files(tmp_path / "f", csv)]
    assert got == ["images_00002.png", "images_00000.png", "images_00001.png"]


def test_frame_files_csv_without_header_and_blank_lines(tmp_path):
    _write(tmp_path / "f", ["x.png", "y.png"])
    csv = tmp_path / "order.csv"
    csv.write_text("y.png,0\n\nx.png,1\n")
    assert [p.name for p in frame_files(tmp_path / "f", csv)] == ["y.png", "x.png"]


def test_frame_files_csv_may_list_a_subset(tmp_path):
    _write(tmp_path / "f", ["a.png", "b.png", "c.png"])
    csv = tmp_path / "order.csv"
    csv.write_text("Image_name,index\nc.png,0\n")
    assert [p.name for p in frame_files(tmp_path / "f", csv)] == ["c.png"]


def test_csv_naming_a_missing_file_is_an_error_naming_it(tmp_path):
    _write(tmp_path / "f", ["a.png"])
    csv = tmp_path / "order.csv"
    csv.write_text("Image_name,index\na.png,0\nimages_00042.png,1\n")
    with pytest.raises(DatasetError, match="images_00042.png"):
        frame_files(tmp_path / "f", csv)


@pytest.mark.parametrize("case", ["no-dir", "empty-dir", "no-csv", "empty-csv", "header-only"])
def test_frame_files_errors(tmp_path, case):
    d = tmp_path / "f"
    csv = None
    if case != "no-dir":
        d.mkdir()
    if case in ("no-csv", "empty-csv", "header-only"):
        _write(d, ["a.png"])
        csv = tmp_path / "order.csv"
        if case == "empty-csv":
            csv.write_text("")
        elif case == "header-only":
            csv.write_text("Image_name,index\n")
    with pytest.raises(DatasetError):
        frame_files(d, csv)


# ----- load_frames ---------------------------------------------------------------------------


def test_load_frames_at_input_size(tmp_path):
    imgs = _write(tmp_path, ["a.png", "b.png"])
    f = load_frames(tmp_path)
    assert f.shape == (2, 7, 7) and f.dtype == np.float64
    np.testing.assert_array_equal(f[0], imgs["a.png"])
    np.testing.assert_array_equal(f[1], imgs["b.png"])
    np.testing.assert_array_equal(load_frames(tmp_path, input_shape=(7, 7)), f)


def test_load_frames_reduces_80x80_to_10x10_with_pixel_3_3_of_each_block(tmp_path):
    imgs = _write(tmp_path, ["a.png", "b.png"], shape=(80, 80))
    f = load_frames(tmp_path, input_shape=(10, 10), stride=8)
    assert f.shape == (2, 10, 10)
    for k, name in enumerate(["a.png", "b.png"]):
        img = imgs[name]
        want = np.array([[img[8 * i + 3, 8 * j + 3] for j in range(10)] for i in range(10)])
        np.testing.assert_array_equal(f[k], want)


def test_load_frames_non_square_selection(tmp_path):
    # 64 wide x 40 high -> (w, h) = (8, 5); row i, column j comes from (8i+3, 8j+3)
    imgs = _write(tmp_path, ["a.png"], shape=(40, 64))
    f = load_frames(tmp_path, input_shape=(8, 5), stride=8)
    assert f.shape == (1, 5, 8)
    np.testing.assert_array_equal(f[0], imgs["a.png"][3::8, 3::8])


def test_load_frames_too_small_is_an_error(tmp_path):
    _write(tmp_path, ["a.png"], shape=(20, 20))
    with pytest.raises(DatasetError, match="20x20"):
        load_frames(tmp_path, input_shape=(10, 10), stride=8)


def test_load_frames_of_different_sizes_is_an_error(tmp_path):
    _write(tmp_path, ["a.png"], shape=(7, 7))
    _write(tmp_path, ["b.png"], shape=(8, 8))
    with pytest.raises(DatasetError, match="different sizes"):
        load_frames(tmp_path)


def test_load_frames_corrupt_png_names_the_file(tmp_path):
    _write(tmp_path, ["a.png"])
    (tmp_path / "b.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(DatasetError, match="b.png"):
        load_frames(tmp_path)


def test_select_pixels_default_pixel_and_roi():
    f = np.arange(2 * 16 * 24).reshape(2, 16, 24)
    np.testing.assert_array_equal(select_pixels(f, 8), f[:, 3::8, 3::8])
    np.testing.assert_array_equal(select_pixels(f, 8, pixel=(0, 7)), f[:, 7::8, 0::8])
    roi = select_pixels(f, 4, roi=((8, 0), (23, 15)))  # x 8..23, y 0..15 -> 16x16 -> 4x4
    np.testing.assert_array_equal(roi, f[:, 1:16:4, 9:24:4])
    np.testing.assert_array_equal(select_pixels(f, 1), f)


# ----- ground truth ---------------------------------------------------------------------------


def test_load_ground_truth_ok(tmp_path):
    gt = np.zeros((5, 4))
    gt[np.arange(4), np.arange(4)] = 1
    np.save(tmp_path / "gt.npy", gt)
    np.testing.assert_array_equal(load_ground_truth(tmp_path / "gt.npy", 5, 4), gt)
    np.testing.assert_array_equal(load_ground_truth(tmp_path / "gt.npy"), gt)


def test_load_ground_truth_rejects_transposed_and_says_so(tmp_path):
    np.save(tmp_path / "gt.npy", np.zeros((4, 5)))  # (references, queries)
    with pytest.raises(DatasetError, match="transpose") as e:
        load_ground_truth(tmp_path / "gt.npy", queries=5, references=4)
    assert "(references, queries)" in str(e.value)


def test_load_ground_truth_rejects_wrong_shapes(tmp_path):
    np.save(tmp_path / "gt.npy", np.zeros((6, 4)))
    with pytest.raises(DatasetError, match="does not match"):
        load_ground_truth(tmp_path / "gt.npy", 5, 4)
    np.save(tmp_path / "gt1.npy", np.zeros(5))
    with pytest.raises(DatasetError, match="2-D"):
        load_ground_truth(tmp_path / "gt1.npy")


def test_load_ground_truth_unreadable(tmp_path):
    (tmp_path / "gt.npy").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="gt.npy"):
        load_ground_truth(tmp_path / "gt.npy")
    with pytest.raises(DatasetError):
        load_ground_truth(tmp_path / "missing.npy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object))  # pickles are refused
    with pytest.raises(DatasetError):
        load_ground_truth(tmp_path / "obj.npy")


@pytest.mark.parametrize(
    "shape,input_shape,stride",
    [((80, 80), (7, 7), 1), ((128, 128), (10, 10), 8)],
    ids=["80x80-into-a-7x7-stride-1-map", "full-128x128-sensor-into-10x10-stride-8"],
)
def test_load_frames_rejects_frames_it_can_only_crop(tmp_path, shape, input_shape, stride):
    # e.g. a Brisbane 7x7 map evaluated on 80x80 hexapod frames gets their top-left 7x7
    # pixels; a full 128x128 sensor frame gets x 0..79 instead of the ROI.
    _write(tmp_path, ["a.png"], shape=shape)
    with pytest.raises(DatasetError, match="a.png|need"):
        load_frames(tmp_path, input_shape=input_shape, stride=stride)


def test_load_frames_with_a_map_preprocessing_takes_sensor_roi_or_input_frames(tmp_path):
    from lensd.io.mapfile import Preprocessing

    pre = Preprocessing()  # 128x128 sensor, ROI (23,0)-(102,79), stride 8, pixel (3,3)
    img = np.zeros((128, 128), np.uint8)
    for j in range(10):
        for i in range(10):
            img[0 + 8 * j + 3, 23 + 8 * i + 3] = 10 * j + i  # the selected pixel of each block
    img[0, 0] = 255  # outside the ROI: must not leak in
    from lensd.io.frames import write_png_gray

    for name, frame in (("sensor", img), ("roi", img[0:80, 23:103]), ("input", img[3:80:8, 26:103:8])):
        d = tmp_path / name
        d.mkdir()
        write_png_gray(d / "a.png", frame)
        out = load_frames(d, preprocessing=pre)
        assert out.shape == (1, 10, 10)
        np.testing.assert_array_equal(out[0], np.arange(100).reshape(10, 10))
    d = tmp_path / "odd"
    d.mkdir()
    write_png_gray(d / "a.png", np.zeros((90, 90), np.uint8))
    with pytest.raises(DatasetError, match="90x90"):
        load_frames(d, preprocessing=pre)
