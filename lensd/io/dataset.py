"""Frame directories on disk: one event-count PNG per place, in CSV order or name order.

The layout the LENS datasets use: ``DIR/images_00000.png ...`` and a CSV of
``Image_name,index`` rows. Frames larger than the network input are reduced by the chip's
centre-pixel selection (80x80 with stride 8 -> 10x10); frames at input size are used as
they are.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from lensd.errors import DataError
from lensd.io.frames import read_png


class DatasetError(DataError):
    """A frame directory, CSV or ground-truth file that cannot be used, and why."""


def frame_files(directory: str | Path, csv_path: str | Path | None = None) -> list[Path]:
    """The frame files of a directory, in CSV order when a CSV is given, else name order."""
    d = Path(directory)
    if not d.is_dir():
        raise DatasetError(f"{d}: not a directory of frames")
    if csv_path is None:
        files = sorted(p for p in d.iterdir() if p.suffix.lower() == ".png")
        if not files:
            raise DatasetError(f"{d}: no .png frames")
        return files
    try:
        with open(csv_path, newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError as e:
        raise DatasetError(f"{csv_path}: {e.strerror or e}") from None
    if not rows:
        raise DatasetError(f"{csv_path}: empty CSV")
    body = rows[1:] if rows[0] and not rows[0][0].lower().endswith(".png") else rows
    files = []
    for n, row in enumerate(body, start=2 if body is not rows else 1):
        if not row or not row[0].strip():
            continue
        p = d / row[0].strip()
        if not p.is_file():
            raise DatasetError(f"{csv_path}:{n}: frame {row[0]!r} not found in {d}")
        files.append(p)
    if not files:
        raise DatasetError(f"{csv_path}: no frames listed")
    return files


def select_pixels(frames: np.ndarray, stride: int, pixel: tuple[int, int] | None = None, roi=None) -> np.ndarray:
    """The chip's stride-k centre-pixel convolution on frames (N, H, W) -> (N, H//k, W//k).

    ``pixel`` (x, y) is the one non-zero kernel weight inside each k x k block, by default
    LENS's (k//2 - 1, k//2 - 1); ``roi`` ((x0, y0), (x1, y1)) inclusive crops first.
    """
    f = np.asarray(frames)
    if roi is not None:
        (x0, y0), (x1, y1) = roi
        f = f[:, y0 : y1 + 1, x0 : x1 + 1]
    if stride <= 1:
        return f
    px, py = pixel if pixel is not None else (stride // 2 - 1, stride // 2 - 1)
    h, w = f.shape[1] // stride, f.shape[2] // stride
    return f[:, py : h * stride : stride, px : w * stride : stride]


def load_frames(directory, csv_path=None, input_shape: tuple[int, int] | None = None, stride: int = 8,
                *, preprocessing=None) -> np.ndarray:
    """Load a frame directory as (N, H, W) float64 event counts (8-bit values as they are).

    With ``preprocessing`` (a map's :class:`~lensd.io.mapfile.Preprocessing`) frames may come
    at the input grid size (used as they are), at the ROI size (centre-pixel selection),
    or at the full sensor size (ROI crop, then selection). With ``input_shape`` (w, h) and
    ``stride`` frames must be w x h or (w*stride) x (h*stride). Any other size is an error
    naming the file: silently cropping a corner would give plausible-looking nonsense.
    """
    files = frame_files(directory, csv_path)
    frames = []
    for p in files:
        try:
            img = read_png(p)
        except ValueError as e:
            raise DatasetError(f"{p}: {e}") from None
        if img.ndim == 3:  # colour frames: the event count is the mean channel
            img = img[..., :3].mean(axis=2)
        frames.append(img)
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise DatasetError(f"{directory}: frames of different sizes {sorted(shapes)}")
    out = np.stack(frames).astype(np.float64)
    hw = out.shape[1:]
    if preprocessing is not None:
        p = preprocessing
        w, h = p.input_shape
        rw, rh = p.roi_size
        sw, sh = p.sensor_size
        if hw == (h, w):
            return out
        if hw == (rh, rw):
            return select_pixels(out, p.stride, tuple(p.pixel))[:, :h, :w]
        if hw == (sh, sw):
            roi = (tuple(p.roi_origin), tuple(p.roi_cut))
            return select_pixels(out, p.stride, tuple(p.pixel), roi=roi)[:, :h, :w]
        raise DatasetError(f"{files[0]}: frames are {hw[1]}x{hw[0]}; this map takes {w}x{h} (input), "
                           f"{rw}x{rh} (ROI) or {sw}x{sh} (sensor)")
    if input_shape is not None:
        w, h = input_shape
        if hw == (h, w):
            return out
        if stride > 1 and hw == (h * stride, w * stride):
            return select_pixels(out, stride)
        raise DatasetError(f"{files[0]}: frames are {hw[1]}x{hw[0]}, need {w}x{h} or {w * stride}x{h * stride}")
    return out


def load_ground_truth(path, queries: int | None = None, references: int | None = None) -> np.ndarray:
    """A (queries x references) ground-truth matrix from .npy, shape-checked."""
    try:
        gt = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not a readable .npy ground truth ({e})") from None
    if gt.ndim != 2:
        raise DatasetError(f"{path}: ground truth must be 2-D (queries x references), got {gt.shape}")
    if queries is not None and references is not None and gt.shape != (queries, references):
        if gt.shape == (references, queries):
            raise DatasetError(
                f"{path}: ground truth is {gt.shape} = (references, queries); lensd expects "
                f"(queries, references) = ({queries}, {references}): transpose it"
            )
        raise DatasetError(f"{path}: ground truth {gt.shape} does not match {queries} queries x {references} references")
    return gt
