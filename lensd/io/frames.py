"""Event-count frames on disk: a minimal PNG codec (8-bit, non-interlaced).

The Brisbane-Event-VPR frames LENS maps from are tiny 8-bit grayscale PNGs, and lensd
writes its own frames the same way.  A few dozen lines of zlib + struct cover every PNG
those tools produce, so the daemon carries no imaging dependency at run time.
"""
from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

from lensd.errors import DataError

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# colour type -> channels; the only ones handled (8-bit gray, gray+alpha, RGB, RGBA)
_CHANNELS = {0: 1, 4: 2, 2: 3, 6: 4}


class PngError(DataError):
    """A PNG this reader does not handle, or a damaged one."""


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png_gray(image: np.ndarray) -> bytes:
    """PNG bytes of a 2-D uint8 image (filter 0 on every row: the frames are tiny)."""
    a = np.asarray(image)
    if a.ndim != 2 or a.dtype != np.uint8:
        raise PngError(f"need a 2-D uint8 array, got {a.dtype} {a.shape}")
    h, w = a.shape
    if h == 0 or w == 0:
        raise PngError("PNG images cannot be empty")
    raw = np.zeros((h, w + 1), dtype=np.uint8)
    raw[:, 1:] = a
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return _SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(raw.tobytes(), 9)) + _chunk(b"IEND", b"")


def write_png_gray(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """Write a 2-D uint8 array as an 8-bit grayscale PNG (atomic: temp file + rename)."""
    from lensd.io.fileio import atomic_write

    atomic_write(path, encode_png_gray(image))


def _paeth_row(raw: np.ndarray, prior: np.ndarray, bpp: int) -> np.ndarray:
    # Sequential along the row by definition; rows are a few dozen pixels here.
    out = raw.astype(np.int32)
    pr = prior.astype(np.int32)
    n = out.size
    for i in range(n):
        a = out[i - bpp] if i >= bpp else 0
        b = pr[i]
        c = pr[i - bpp] if i >= bpp else 0
        p = a + b - c
        pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
        pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
        out[i] = (out[i] + pred) & 0xFF
    return out.astype(np.uint8)


def _average_row(raw: np.ndarray, prior: np.ndarray, bpp: int) -> np.ndarray:
    out = raw.astype(np.int32)
    pr = prior.astype(np.int32)
    for i in range(out.size):
        a = out[i - bpp] if i >= bpp else 0
        out[i] = (out[i] + ((a + pr[i]) >> 1)) & 0xFF
    return out.astype(np.uint8)


def _sub_row(raw: np.ndarray, bpp: int) -> np.ndarray:
    # Sub is a running sum per channel, mod 256: vectorisable.
    n = raw.size
    pad = (-n) % bpp
    r = np.concatenate([raw, np.zeros(pad, np.uint8)]).reshape(-1, bpp).astype(np.int64)
    return (np.cumsum(r, axis=0) & 0xFF).astype(np.uint8).ravel()[:n]


def decode_png(data: bytes, name: str = "<bytes>") -> np.ndarray:
    """Decode PNG bytes: (h, w) for gray, (h, w, c) for gray+alpha/RGB/RGBA, uint8."""
    if not data.startswith(_SIGNATURE):
        raise PngError(f"{name}: not a PNG file")
    pos, header, idat = len(_SIGNATURE), None, []
    while True:
        if pos + 8 > len(data):
            raise PngError(f"{name}: truncated (no IEND chunk)")
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        crc = data[pos + 8 + length : pos + 12 + length]
        if len(body) != length or len(crc) != 4:
            raise PngError(f"{name}: truncated {kind.decode('latin-1')} chunk")
        if struct.unpack(">I", crc)[0] != zlib.crc32(kind + body) & 0xFFFFFFFF:
            raise PngError(f"{name}: CRC mismatch in {kind.decode('latin-1')} chunk")
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        elif kind == b"PLTE":
            pass  # checked through the colour type below
        elif not (kind[0] & 0x20):  # an unknown critical chunk
            raise PngError(f"{name}: unsupported critical chunk {kind.decode('latin-1')}")
    if header is None:
        raise PngError(f"{name}: no IHDR chunk")
    w, h, depth, ctype, comp, filt, interlace = header
    if depth != 8:
        raise PngError(f"{name}: bit depth {depth} not supported (8-bit only)")
    if ctype not in _CHANNELS:
        what = "palette" if ctype == 3 else f"colour type {ctype}"
        raise PngError(f"{name}: {what} images not supported (gray, gray+alpha, RGB, RGBA only)")
    if comp != 0 or filt != 0:
        raise PngError(f"{name}: unknown compression/filter method")
    if interlace != 0:
        raise PngError(f"{name}: interlaced PNG not supported")
    bpp = _CHANNELS[ctype]
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as e:
        raise PngError(f"{name}: corrupt image data ({e})") from e
    stride = w * bpp
    if len(raw) != h * (stride + 1):
        raise PngError(f"{name}: image data is {len(raw)} bytes, expected {h * (stride + 1)}")
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, stride + 1)
    out = np.empty((h, stride), dtype=np.uint8)
    prior = np.zeros(stride, dtype=np.uint8)
    for r in range(h):
        ftype, line = rows[r, 0], rows[r, 1:]
        if ftype == 0:
            cur = line
        elif ftype == 1:
            cur = _sub_row(line, bpp)
        elif ftype == 2:
            cur = line + prior  # uint8 wraps mod 256, as the filter wants
        elif ftype == 3:
            cur = _average_row(line, prior, bpp)
        elif ftype == 4:
            cur = _paeth_row(line, prior, bpp)
        else:
            raise PngError(f"{name}: row {r} has unknown filter type {ftype}")
        out[r] = cur
        prior = out[r]
    return out.reshape(h, w) if bpp == 1 else out.reshape(h, w, bpp)


def read_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an 8-bit non-interlaced PNG (gray -> (h, w); otherwise (h, w, channels))."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise PngError(f"{p}: cannot read ({e})") from e
    return decode_png(data, str(p))
