"""The demo route: a synthetic mapping and localisation traverse and a map trained on it.

So that a fresh install runs end to end with no files from anywhere: ``lensd demo-data
OUTDIR`` (its command line is in :mod:`lensd.cli.main`) writes everything to look at, and the
daemon's default configuration builds (once, then caches) the same assets for its
software Speck.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np

from lensd.core import models
from lensd.core.events import EventError
from lensd.core.frontend import FrontEnd
from lensd.core.network import TrainConfig
from lensd.io import mapfile, synth
from lensd.io.eventfiles import open_events, write_events_npy
from lensd.io.mapfile import Place, Preprocessing
from lensd.maps import pipeline

DEMO_SECONDS = 90.0
DEMO_SEED = 0
DEMO_SEQUENCE_LENGTH = 4
MIN_SECONDS = 2 * DEMO_SEQUENCE_LENGTH
"""The shortest demo route: enough places for the sequence matcher to warm up and then
localise (a 1-place route trains and evaluates to nothing)."""

Progress = Callable[[int, int, str], None]


def cache_dir() -> Path:
    """Where generated demo assets live: $LENSD_CACHE_DIR, systemd's $CACHE_DIRECTORY,
    $XDG_CACHE_HOME/lensd or ~/.cache/lensd."""
    for var in ("LENSD_CACHE_DIR", "CACHE_DIRECTORY"):
        if os.environ.get(var):
            return Path(os.environ[var].split(":")[0])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lensd"


def route_config(seconds: float = DEMO_SECONDS, seed: int = DEMO_SEED) -> synth.RouteConfig:
    return synth.RouteConfig(seed=seed, duration_s=seconds)


def train_route_map(pair: synth.RoutePair, *, seed: int = 0, sequence_length: int = DEMO_SEQUENCE_LENGTH,
                    model: str = models.DEFAULT_KIND, progress: Progress | None = None) -> mapfile.PlaceMap:
    """A map of the route's reference traverse, with place positions.

    ``model``: the map kind (:data:`lensd.core.models.DEFAULT_KIND`, or ``stdp``). ``seed`` is the
    STDP training seed; a template map has no random start, so there it is only recorded
    (two seeds still give two distinct maps, which the swap tests rely on).
    ``progress(done, total, what)`` follows the training epochs."""
    pre = Preprocessing(sensor_size=tuple(pair.config.sensor_size))
    front = FrontEnd.from_preprocessing(pre)
    frames = synth.input_frames(pair.reference, pair.config, front)
    counts = frames.reshape(len(frames), -1).astype(np.float64)
    places = [Place(i, name=f"demo-{i:04d}", position=(float(x), float(y)))
              for i, (x, y) in enumerate(pair.reference.place_positions[: len(counts)])]
    from lensd.core.chip import max_features

    cfg = TrainConfig(seed=seed, features=max_features(counts.shape[1], len(counts), pre))
    m = pipeline.make_map(counts, cfg, preprocessing=pre, places=places, model=model,
                          sequence_length=sequence_length, source=f"demo route seed {pair.config.seed}",
                          progress=progress)
    if model != "stdp":
        m.training["seed"] = int(seed)
    # the map's inputs are event counts; the PNG frames demo-data writes beside it are
    # counts x FRAME_SCALE (8-bit): lensd eval brings them back (a map that keeps the level,
    # as template maps of flat frames do, must see its own units)
    m.training["frame_scale"] = float(synth.FRAME_SCALE)
    t, idx = front(pair.reference.events)  # the daemon sees events: calibrate on them
    t0 = (int(pair.reference.events["t"][0]) // 1_000_000) * 1_000_000 if len(t) else 0
    pipeline.calibrate_events(m, t - t0, idx, len(counts))
    return m


def demo_assets(seconds: float = DEMO_SECONDS, seed: int = DEMO_SEED, directory: Path | None = None,
                progress: Progress | None = None) -> tuple[Path, Path]:
    """(map path, query events path) of the demo route, generated on first use
    (``progress(done, total, what)`` follows the route's rendering and the training).

    The query events are cached as a plain ``query_events.npy``, which the software Speck
    streams with no decompression. The directory's name changes with what the map is built
    from (v2: features as many as fit; v3: the map kind in the name; v4: template maps keep
    the level of flat frames and record their frame scale), so a cache of another kind is
    rebuilt, never reused.
    """
    d = asset_dir(seconds, seed, directory)
    mp, qp = d / "demo.lensmap", d / "query_events.npy"
    if mp.is_file() and qp.is_file():
        try:
            mapfile.load(mp)
            open_events(qp)  # the header at least is sound
            return mp, qp
        except (mapfile.MapError, EventError):
            pass  # a damaged cache is rebuilt
    d.mkdir(parents=True, exist_ok=True)
    pair = synth.generate_route(route_config(seconds, seed), progress=progress)
    write_events_npy(qp, pair.query.events)
    mapfile.save(train_route_map(pair, progress=progress), mp)
    del pair
    _give_memory_back()
    return mp, qp


def _give_memory_back() -> None:
    """Building the route peaks at ~650 MB; glibc keeps what was freed (a daemon that built
    its demo on first start would hold 220 MB instead of 65). Hand it back where we can."""
    import ctypes
    import ctypes.util
    import gc

    gc.collect()
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):  # not glibc: nothing to do
        return
    trim(0)


def asset_dir(seconds: float = DEMO_SECONDS, seed: int = DEMO_SEED, directory: Path | None = None) -> Path:
    """The directory :func:`demo_assets` caches this route's assets in."""
    # v5: template maps store the paced matcher; a v4 demo map (flexible) is rebuilt once
    return (directory or cache_dir()) / f"demo-v5-{models.DEFAULT_KIND}-{seed}-{int(seconds)}s"


def is_cached(seconds: float = DEMO_SECONDS, seed: int = DEMO_SEED, directory: Path | None = None) -> bool:
    """Whether :func:`demo_assets` would return at once (nothing to build)."""
    d = asset_dir(seconds, seed, directory)
    return (d / "demo.lensmap").is_file() and (d / "query_events.npy").is_file()
