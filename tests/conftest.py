"""Shared fixtures. Keep this small: each fixture here is reused across test modules."""
from __future__ import annotations

import os as _os
import sys as _sys
import tempfile as _tempfile
from collections.abc import Callable
from pathlib import Path as _Path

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


# ----- the host guard: no test writes to /var/lib/lensd, /etc/lensd or the user's home -----
#
# An audit hook (tests/hostguard/guard.py) sees every open-for-writing, mkdir, rename,
# remove, rmtree and chmod, in this process and -- through tests/hostguard/sitecustomize.py,
# put on the children's PYTHONPATH -- in every Python child a test starts (the daemons under
# test, the CLIs). A hit is appended to a log; the test that was running fails. Children also
# get a throw-away HOME and XDG directories, so a default path lands in a temporary directory.
# (Nothing is compared on disk: other users of the machine may touch those directories.)

_GUARD_DIR = _Path(__file__).resolve().parent / "hostguard"
_sys.path.insert(0, str(_GUARD_DIR))
import guard as _hostguard  # noqa: E402

# (a pytest run inside a test -- the guard's own test -- inherits the throw-away HOME: it
# is told the real one)
_REAL_HOME = _os.path.realpath(_os.environ.get("LENSD_TEST_REAL_HOME") or _os.path.expanduser("~"))
_os.environ["LENSD_TEST_REAL_HOME"] = _REAL_HOME
_GUARD_LOG = _os.environ.get("LENSD_TEST_GUARD_LOG") or _os.path.join(
    _tempfile.mkdtemp(prefix="lensd-hostguard-"), "hits.log")
_os.environ.update(
    LENSD_TEST_GUARD_LOG=_GUARD_LOG,
    LENSD_TEST_PROTECTED=_os.pathsep.join(("/var/lib/lensd", "/etc/lensd", _REAL_HOME)),
    LENSD_TEST_ALLOWED=_os.pathsep.join(sorted({_os.path.realpath(p) for p in (
        str(_Path(__file__).resolve().parents[1]),  # this checkout (.pytest_cache, __pycache__)
        _sys.prefix, _sys.base_prefix, _sys.exec_prefix, _tempfile.gettempdir(),
        *(p for p in _sys.path if p and _os.path.isdir(p) and "site-packages" in p))})),
    PYTHONPATH=_os.pathsep.join([str(_GUARD_DIR), *filter(None, [_os.environ.get("PYTHONPATH")])]),
)
_hostguard.install()


def _log_size() -> int:
    try:
        return _os.path.getsize(_GUARD_LOG)
    except OSError:
        return 0


@pytest.fixture(scope="session", autouse=True)
def _throwaway_home(tmp_path_factory):
    """Children of the tests (daemons, CLIs) see a HOME and XDG directories of their own."""
    home = tmp_path_factory.mktemp("home")
    names = ("HOME", "XDG_CACHE_HOME", "XDG_CONFIG_HOME", "XDG_STATE_HOME", "XDG_DATA_HOME")
    saved = {k: _os.environ.get(k) for k in names}
    _os.environ["HOME"] = str(home)
    for k, sub in zip(names[1:], (".cache", ".config", ".local/state", ".local/share")):
        _os.environ[k] = str(home / sub)
    yield home
    for k, v in saved.items():
        if v is None:
            _os.environ.pop(k, None)
        else:
            _os.environ[k] = v


@pytest.fixture(autouse=True)
def _host_guard():
    """Fail a test that wrote (itself or through a child) to /var/lib/lensd, /etc/lensd or ~."""
    start = _log_size()
    _hostguard.STATE["on"] = True
    try:
        yield
    finally:
        _hostguard.STATE["on"] = False
    if _log_size() > start:
        with open(_GUARD_LOG, encoding="utf-8", errors="replace") as f:
            f.seek(start)
            hits = list(dict.fromkeys(f.read().splitlines()))
        pytest.fail("this test touched the host, outside its temporary directories: " + "; ".join(hits[:6]),
                    pytrace=False)


@pytest.fixture
def pair():
    """``(robot, other, endpoint)``: a listening peer (the robot's bus) and a client connected
    to it, on loopback with scouting and gossip off."""
    from helpers import listening_peer

    from lensd.bus.session import Bus
    from lensd.config import ZenohConfig

    opened = []
    try:
        robot, ep = listening_peer("r1")
        opened.append(robot)
        other = Bus.open(ZenohConfig(mode="client", listen=(), connect=(ep,), scouting=False, gossip=False))
        opened.append(other)
        yield robot, other, ep
    finally:
        for b in reversed(opened):
            b.close()

