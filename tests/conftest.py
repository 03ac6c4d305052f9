"""Shared fixtures. Keep this small: each fixture here is reused across test modules."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from lensd.core.chip import ChipNetwork
from lensd.core.network import LensNetwork
from lensd.io.mapfile import Place, PlaceMap, Preprocessing


def _make_small_map(seed: int = 0) -> PlaceMap:
    """9 inputs (3x3), 12 features, 5 places; chip arrays by plain rounding."""
    rng = np.random.default_rng(seed)
    inputs, features, places = 9, 12, 5
    net = LensNetwork(
        w_feat=rng.normal(0.0, 0.5, (features, inputs)).astype(np.float32),
        w_out=rng.normal(0.0, 0.5, (places, features)).astype(np.float32),
        thr_feat=rng.uniform(0.5, 2.0, features).astype(np.float32),
        thr_out=rng.uniform(0.5, 2.0, places).astype(np.float32),
        input_scale=1.0 / 255.0,
    )
    scale_feat = float(np.abs(net.w_feat).max()) / 127.0
    scale_out = float(np.abs(net.w_out).max()) / 127.0
    chip = ChipNetwork(
        w_feat=np.round(net.w_feat / scale_feat).astype(np.int8),
        w_out=np.round(net.w_out / scale_out).astype(np.int8),
        thr_feat=np.round(net.thr_feat / scale_feat).astype(np.int16),
        thr_out=np.round(net.thr_out / scale_out).astype(np.int16),
        scale_feat=scale_feat,
        scale_out=scale_out,
    )
    return PlaceMap(
        network=net,
        chip=chip,
        preprocessing=Preprocessing(sensor_size=(3, 3), roi_origin=(0, 0), roi_cut=(2, 2), stride=1, pixel=(0, 0)),
        places=[
            Place(0, "dock", (0.0, 0.0)),
            Place(1, "corridor", (2.5, -1.0)),
            Place(2),
            Place(3, "lab"),
            Place(4, position=(7.25, 3.0)),
        ],
        matching={"sequence_length": 4, "min_spikes": 1},
        calibration={
            "place_mean": rng.uniform(1.0, 5.0, places).astype(np.float32),
            "place_std": rng.uniform(0.5, 1.5, places).astype(np.float32),
        },
        training={"seed": seed, "epochs": 3, "train_seconds": 1.5},
        source="test",
        created="2024-01-01T00:00:00Z",
    )


@pytest.fixture(scope="session")
def small_map_factory() -> Callable[..., PlaceMap]:
    """``factory(seed=0)`` -> a fresh small PlaceMap (usable from wider-scoped fixtures)."""
    return _make_small_map


@pytest.fixture
def small_map(small_map_factory: Callable[..., PlaceMap]) -> PlaceMap:
    """A fresh small valid PlaceMap: 9 inputs, 12 features, 5 places."""
    return small_map_factory()


# ----- toy place data and a map trained on it (tests/test_network.py, tests/test_chip.py) -----

TOY_PLACES, TOY_INPUTS = 40, 49


def _toy_places(seed: int = 123) -> tuple[np.ndarray, np.ndarray]:
    """40 distinctive random 8-bit 7x7 patterns (flat) and queries = pattern + noise (sd 30)."""
    rng = np.random.default_rng(seed)
    ref = rng.integers(0, 256, (TOY_PLACES, TOY_INPUTS)).astype(np.float64)
    qry = np.clip(np.rint(ref + rng.normal(0.0, 30.0, ref.shape)), 0, 255)
    return ref, qry


@pytest.fixture(scope="session")
def toy_places() -> tuple[np.ndarray, np.ndarray]:
    """``(references, queries)``, each (40 places, 49 inputs) event counts 0..255; query i is
    reference i plus noise. Read-only: copy before changing."""
    return _toy_places()


@pytest.fixture(scope="session")
def toy_map(toy_places) -> PlaceMap:
    """A map trained, quantised and calibrated on ``toy_places`` (seed 0, input_scale 1/255).
    Shared by the session: do not mutate."""
    from lensd.core.network import TrainConfig
    from lensd.maps import pipeline

    return pipeline.make_map(toy_places[0], TrainConfig(seed=0), input_scale=1.0 / 255.0)


@pytest.fixture(scope="session")
def teach_route(tmp_path_factory):
    """``(dir, map_id, pair)``: the 12 s synthetic route of seed 4, made once per session: a
    map of it in ``dir/a.lensmap`` (as ``helpers.start_daemon`` wants) and its query
    events in ``dir/query.npz``."""
    from lensd.io import mapfile, synth
    from lensd.io.eventfiles import write_events_npz
    from lensd.maps.demo import train_route_map

    d = tmp_path_factory.mktemp("teachroute")
    pair = synth.generate_route(synth.RouteConfig(seed=4, duration_s=12.0))
    m = train_route_map(pair, sequence_length=3)
    mapfile.save(m, d / "a.lensmap")
    write_events_npz(d / "query.npz", pair.query.events)
    return d, m.map_id, pair
