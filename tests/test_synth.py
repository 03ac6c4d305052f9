"""The synthetic route and the PNG codec it writes frames with."""
from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lensd.core.events import validate
from lensd.io.eventfiles import read_events
from lensd.io.frames import PngError, decode_png, encode_png_gray, read_png, write_png_gray
from lensd.io.synth import (
    FRAME_SCALE,
    Camera,
    DvsSensor,
    Motion,
    RouteConfig,
    counts_to_uint8,
    generate_route,
    ground_truth,
    input_frames,
    make_world,
    simulate,
    write_route,
)

SHORT = RouteConfig(seed=7, duration_s=6.0, reference_stops=0, query_stops=1, stop_s=1.0)
BRISBANE_PNG = Path("/work/shared/data/brisbane-event-vpr/sunset1/images_00000.png")


@pytest.fixture(scope="module")
def pair():
    return generate_route(SHORT)


# ----------------------------------------------------------------------------- route


def test_deterministic(pair):
    again = generate_route(SHORT)
    assert again.reference.events.tobytes() == pair.reference.events.tobytes()
    assert again.query.events.tobytes() == pair.query.events.tobytes()
    assert np.array_equal(again.ground_truth, pair.ground_truth)
    other = generate_route(replace(SHORT, seed=8, duration_s=2.0))
    assert other.reference.events[:1000].tobytes() != pair.reference.events[:1000].tobytes()


def test_events_valid(pair):
    for trav in (pair.reference, pair.query):
        ev = trav.events
        validate(ev, sensor_size=(128, 128))
        assert ev.size > 0 and ev["t"][-1] < trav.duration_us
        assert 0.3 < ev["p"].mean() < 0.7  # both polarities, roughly balanced
        assert trav.duration_us == trav.n_places * SHORT.bin_us
        assert trav.place_positions.shape == (trav.n_places, 2)
        rate = ev.size / (trav.duration_us * 1e-6)
        assert 20_000 < rate < 1_000_000


def test_speed_profiles_differ(pair):
    vr, vq = pair.reference.speed_mps, pair.query.speed_mps
    assert vr.min() >= 0 and vq.min() >= 0 and vr.max() <= SHORT.speed_range_mps[1] + 1e-9
    n = min(vr.size, vq.size)
    assert np.abs(vr[:n] - vq[:n]).max() > 0.5
    assert vq.min() == 0.0  # the query stops once
    # both traverses drive (about) the same stretch of street
    assert abs(pair.reference.s_at_bin[-1] - pair.query.s_at_bin[-1]) < 10.0


def test_ground_truth_orientation(pair):
    gt = pair.ground_truth
    assert gt.shape == (pair.query.n_places, pair.reference.n_places)
    assert gt.dtype == np.float64 and np.all(gt.sum(axis=1) == 1)
    match = gt.argmax(axis=1)
    assert np.all(np.diff(match) >= 0)  # along the route, monotone
    s_q, s_r = pair.query.s_at_bin, pair.reference.s_at_bin
    assert np.allclose(np.abs(s_r[match] - s_q), np.abs(s_q[:, None] - s_r[None]).min(axis=1))


def test_ground_truth_tolerance():
    gt = ground_truth(np.array([0.0, 10.0]), np.array([0.0, 4.0, 8.0, 12.0]), tolerance_m=4.5)
    assert gt.tolist() == [[1, 1, 0, 0], [0, 0, 1, 1]]


def test_query_drives_offset_laterally(pair):
    # distance of each query place from the reference's polyline ~ lateral_offset_m
    ref, q = pair.reference.place_positions, pair.query.place_positions
    a, b = ref[:-1], ref[1:]
    ab = b - a
    t = np.clip(((q[:, None] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0, 1)
    dist = np.linalg.norm(q[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(axis=1)
    inner = dist[1:-1]  # the ends may lie beyond the reference polyline
    assert 0.15 < np.median(inner) < 0.7, inner


def test_write_route(tmp_path):
    cfg = replace(SHORT, duration_s=3.0)
    pair = generate_route(cfg)
    out = write_route(pair, tmp_path / "route")
    meta = json.loads((out / "route.json").read_text())
    assert meta["frame_scale"] == FRAME_SCALE and meta["config"]["seed"] == cfg.seed
    ref_csv = (out / "reference.csv").read_text().splitlines()
    assert ref_csv[0] == "Image_name,index" and ref_csv[1] == "images_00000.png,0"
    assert len(ref_csv) == pair.reference.n_places + 1
    frames = counts_to_uint8(input_frames(pair.reference, cfg))
    for k in range(pair.reference.n_places):
        img = read_png(out / "reference" / f"images_{k:05d}.png")
        assert img.shape == (10, 10) and np.array_equal(img, frames[k])
    assert np.load(out / "ground_truth.npy").shape == pair.ground_truth.shape
    assert np.array_equal(read_events(out / "query.npz"), pair.query.events)
    assert (out / "places.csv").read_text().startswith("index,x,y\n0,")


def test_counts_to_uint8_saturates():
    assert counts_to_uint8(np.array([0, 1, 31, 32, 1000]), 8).tolist() == [0, 8, 248, 255, 255]


# ----------------------------------------------------------------------------- pixel model


def test_static_scene_gives_only_noise():
    cfg = replace(SHORT, noise_hz=0.0, hot_pixels=0)
    world = make_world(50.0, cfg, np.random.default_rng(0))
    n = 200  # 2 s at 10 ms
    still = Motion(np.full(n, 10.0), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), cfg.step_us)
    ev = simulate(world, still, cfg, np.random.default_rng(1))
    assert ev.size == 0
    noisy = replace(cfg, noise_hz=3.0)
    ev = simulate(world, still, noisy, np.random.default_rng(1))
    expected = 3.0 * 128 * 128 * 2.0
    assert abs(ev.size - expected) < 5 * np.sqrt(expected)
    # the same camera driving at 5 m/s sees the world move
    moving = replace(still, s=10.0 + np.arange(n) * 0.05)
    assert simulate(world, moving, cfg, np.random.default_rng(1)).size > 10_000


def test_moving_edge_gives_on_and_off():
    # A bright bar sweeping right over a dark background: the leading edge brightens
    # pixels (ON), the trailing edge darkens them (OFF).
    w, h, steps = 32, 4, 60
    xs = np.arange(w)
    frames = np.empty((steps, h, w), np.float32)
    for k in range(steps):
        lead = 2 + 0.5 * k
        bar = (xs < lead) & (xs >= lead - 6)
        frames[k] = np.where(bar, 1.0, 0.0)[None, :]
    sensor = DvsSensor((w, h), np.random.default_rng(0), contrast=0.2, contrast_sigma=0.0, refractory_us=100, step_us=1000)
    ev = sensor.process(frames, 0)
    validate(ev, sensor_size=(w, h))
    on, off = ev[ev["p"] == 1], ev[ev["p"] == 0]
    assert on.size > 0 and off.size > 0
    # each pixel crossed by both edges: ON first, then OFF, 5 events each (1.0 / 0.2)
    px = 15
    seq = ev[ev["x"] == px]
    assert seq["p"][: seq.size // 2].tolist() == [1] * (seq.size // 2)
    assert seq["p"][seq.size // 2 :].tolist() == [0] * (seq.size - seq.size // 2)
    assert np.count_nonzero((ev["x"] == px) & (ev["p"] == 1)) == 5 * h


def test_dvs_matches_per_pixel_reference():
    rng = np.random.default_rng(1)
    steps, p = 60, 24
    logs = np.cumsum(rng.normal(0, 0.3, (steps, 1, p)), axis=0).astype(np.float32)
    sensor = DvsSensor((p, 1), np.random.default_rng(2), refractory_us=250, step_us=1000)
    ev = np.concatenate([sensor.process(logs[:25], 0), sensor.process(logs[25:], 25_000)])
    validate(ev)
    c = 1.0 / sensor.inv_c.astype(np.float64)
    n_on, n_off = np.zeros(p, int), np.zeros(p, int)
    for j in range(p):  # the textbook per-pixel loop
        ref = float(logs[0, 0, j])
        for k in range(1, steps):
            m = int(np.trunc((float(logs[k, 0, j]) - ref) / c[j]))
            e = min(abs(m), sensor.max_per_step)
            n_on[j] += e if m > 0 else 0
            n_off[j] += e if m < 0 else 0
            ref += m * c[j]
    got_on = np.bincount(ev["x"][ev["p"] == 1], minlength=p)
    got_off = np.bincount(ev["x"][ev["p"] == 0], minlength=p)
    # float32 vs float64 references may differ at an exact threshold tie, nowhere else
    assert np.abs(got_on - n_on).sum() <= 2 and np.abs(got_off - n_off).sum() <= 2


def test_camera_geometry():
    cam = Camera((128, 128), 60.0, 1.5)
    az = cam.column_angles()
    assert np.isclose(az[-1] - az[0], np.radians(60.0) * 127 / 128, rtol=0.02)
    assert cam.row_elevations()[0] > 0 > cam.row_elevations()[-1]  # row 0 is the top


# ----------------------------------------------------------------------------- PNG


def _png_with_filters(img: np.ndarray, filters: list[int], colour: int = 0) -> bytes:
    """An independent PNG encoder applying the given filter type to each row."""
    h, w = img.shape[:2]
    bpp = 1 if img.ndim == 2 else img.shape[2]
    rows = img.reshape(h, w * bpp).astype(np.int64)
    raw = bytearray()
    prior = np.zeros(w * bpp, np.int64)
    for r in range(h):
        cur, f = rows[r], filters[r % len(filters)]
        left = np.concatenate([np.zeros(bpp, np.int64), cur[:-bpp]])
        upleft = np.concatenate([np.zeros(bpp, np.int64), prior[:-bpp]])
        if f == 0:
            out = cur
        elif f == 1:
            out = cur - left
        elif f == 2:
            out = cur - prior
        elif f == 3:
            out = cur - (left + prior) // 2
        else:
            p = left + prior - upleft
            pa, pb, pc = np.abs(p - left), np.abs(p - prior), np.abs(p - upleft)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prior, upleft))
            out = cur - pred
        raw += bytes([f]) + bytes((out % 256).astype(np.uint8))
        prior = cur

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(raw))) + chunk(b"IEND", b"")


def test_png_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    for shape in [(1, 1), (7, 7), (10, 10), (3, 17)]:
        img = rng.integers(0, 256, shape).astype(np.uint8)
        write_png_gray(tmp_path / "a.png", img)
        back = read_png(tmp_path / "a.png")
        assert back.dtype == np.uint8 and np.array_equal(back, img)


@pytest.mark.parametrize("colour, channels", [(0, 1), (2, 3), (6, 4), (4, 2)])
def test_png_all_filter_types(colour, channels):
    rng = np.random.default_rng(colour)
    shape = (12, 9) if channels == 1 else (12, 9, channels)
    img = np.cumsum(rng.integers(0, 40, shape), axis=1).astype(np.uint8)  # smooth-ish, wraps
    data = _png_with_filters(img, [0, 1, 2, 3, 4], colour)
    assert np.array_equal(decode_png(data), img)


def test_png_matches_pillow():
    pil = pytest.importorskip("PIL.Image", reason="Pillow not installed (test extra)")
    rng = np.random.default_rng(5)
    for mode, shape in [("L", (20, 30)), ("RGB", (20, 30, 3)), ("RGBA", (20, 30, 4))]:
        img = np.cumsum(rng.integers(0, 9, shape), axis=0).astype(np.uint8)
        buf = io.BytesIO()
        pil.fromarray(img, mode).save(buf, format="PNG")
        assert np.array_equal(decode_png(buf.getvalue()), img)
    # and Pillow reads ours
    ours = rng.integers(0, 256, (10, 10)).astype(np.uint8)
    assert np.array_equal(np.asarray(pil.open(io.BytesIO(encode_png_gray(ours)))), ours)


def test_read_brisbane_png():
    if not BRISBANE_PNG.is_file():
        pytest.skip(f"Brisbane-Event-VPR frames not present at {BRISBANE_PNG}")
    img = read_png(BRISBANE_PNG)
    assert img.shape == (7, 7) and img.dtype == np.uint8


def test_png_errors(tmp_path):
    good = encode_png_gray(np.zeros((4, 4), np.uint8))
    with pytest.raises(PngError, match="not a PNG"):
        decode_png(b"GIF89a....")
    with pytest.raises(PngError, match="truncated"):
        decode_png(good[:-20])
    bad_crc = bytearray(good)
    bad_crc[20] ^= 1  # inside IHDR
    with pytest.raises(PngError, match="CRC"):
        decode_png(bytes(bad_crc))

    def with_header(depth=8, colour=0, interlace=0):
        ihdr = struct.pack(">IIBBBBB", 4, 4, depth, colour, 0, 0, interlace)
        body = good[8 + 25 :]  # keep IDAT and IEND
        hdr = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
        return good[:8] + hdr + body

    with pytest.raises(PngError, match="bit depth 16"):
        decode_png(with_header(depth=16))
    with pytest.raises(PngError, match="palette"):
        decode_png(with_header(colour=3))
    with pytest.raises(PngError, match="interlaced"):
        decode_png(with_header(interlace=1))
    with pytest.raises(PngError, match="2-D uint8"):
        encode_png_gray(np.zeros((4, 4), np.int32))
    with pytest.raises(PngError, match="cannot read"):
        read_png(tmp_path / "missing.png")


@pytest.mark.parametrize("profile", ["steady", "speed-change"])
def test_query_profiles(profile):
    from lensd.io import synth

    cfg = RouteConfig(seed=2, duration_s=6.0, reference_stops=0, query_stops=1, stop_s=1.0,
                      query_profile=profile, speed_change_s=3.0)
    pair = synth.generate_route(cfg)
    vq, vr = pair.query.speed_mps, pair.reference.speed_mps
    if profile == "steady":
        assert np.ptp(vq) == 0 and np.ptp(vr) == 0 and vq[0] == vr[0]
    else:
        assert vq.max() > 2.0 * vq.min() and vq.min() > 0
    assert pair.query.s_at_bin[-1] <= pair.reference.s_at_bin[-1] + 10 * vq.max()


def test_unknown_query_profile_is_refused():
    from lensd.io import synth

    with pytest.raises(ValueError, match="query_profile"):
        synth.generate_route(RouteConfig(duration_s=2.0, query_profile="zigzag"))


@pytest.mark.parametrize("profile", ["steady-hard", "legged", "changed"])
def test_the_hard_steady_legged_and_changed_profiles(profile):
    """steady-hard: both drives at one speed (the ground truth is the diagonal), the query
    seen further off the line, in lower contrast and with more noise; legged: the pace
    oscillates with the gait and wanders, no stops; changed: the steady teach drive, the
    query through a changed street; the other profiles' configs unchanged."""
    from lensd.io import synth

    cfg = RouteConfig(seed=1, duration_s=4.0, sensor_size=(32, 32), query_profile=profile)
    pair = synth.generate_route(cfg)
    vq, vr = pair.query.speed_mps, pair.reference.speed_mps
    if profile in ("steady-hard", "changed"):
        assert np.ptp(vq) == 0 and np.ptp(vr) == 0 and vq[0] == vr[0]
        calm = synth.generate_route(replace(cfg, query_profile="steady"))
        assert np.array_equal(calm.reference.events, pair.reference.events)  # the same teach drive
        assert not np.array_equal(calm.query.events, pair.query.events)
    else:
        assert vq.min() > 0 and np.ptp(vq) > 0.3 * vq.mean() and np.ptp(vr) > 0.3 * vr.mean()
    keys = cfg.to_json()
    assert keys["query_profile"] == profile
    prefix = {"steady-hard": "hard_", "legged": "gait_", "changed": "changed_"}[profile]
    assert any(k.startswith(prefix) for k in keys)
    assert not any(k.startswith(("gait_", "hard_", "changed_")) for k in RouteConfig().to_json())


def test_a_changed_street_moves_objects_and_relights_facades_but_keeps_its_geometry():
    from lensd.io import synth

    cfg = RouteConfig(seed=4, query_profile="changed")
    world = synth.make_world(400.0, cfg, np.random.default_rng(0))
    other = synth.change_world(world, cfg, np.random.default_rng(1))
    before, after = synth._runs(world.near_height > 0), synth._runs(other.near_height > 0)
    kept = set(before) & set(after)
    assert 0.3 < 1 - len(kept) / len(before) < 0.7  # about half of the objects moved
    assert abs(len(after) - len(before)) < 0.25 * len(before)  # as many drawn anew (some overlap)
    assert np.array_equal(world.mid_height, other.mid_height)
    assert np.array_equal(world.ground_tone, other.ground_tone)
    facades = synth._runs(world.mid_height > 0)
    shifts = [float(np.mean(other.mid_tone[a:b] - world.mid_tone[a:b])) for a, b in facades]
    assert 0.2 < np.std(shifts) < 0.5  # changed_facade_tone 0.35
    flipped = [np.any(world.mid_window[a:b]) and np.array_equal(other.mid_window[a:b], -world.mid_window[a:b])
               for a, b in facades]
    assert 0 < sum(flipped) < len(facades)
    untouched = synth.change_world(world, replace(cfg, changed_near_fraction=0.0, changed_facade_tone=0.0,
                                                  changed_window_flip=0.0, changed_far_tone=0.0),
                                   np.random.default_rng(1))
    for name in ("near_height", "near_tone", "mid_tone", "mid_window", "far_tone"):
        assert np.array_equal(getattr(untouched, name), getattr(world, name)), name


def test_legged_pace_oscillates_with_the_gait():
    from lensd.io import synth

    cfg = RouteConfig(query_profile="legged")
    v, f = synth.legged_speed(np.random.default_rng(0), 3000, cfg)
    assert 0.8 * cfg.gait_hz <= f <= 1.2 * cfg.gait_hz
    v0 = float(np.mean(cfg.speed_range_mps))
    assert abs(v.mean() / v0 - 1) < 0.15 and v.std() / v0 > 0.15 and v.min() >= 0.1 * v0
