"""What several test modules share: the daemon as a subprocess or in process on loopback,
a collector of its messages, the teach client, small maps and sensor events made to order.

Test modules import from here, never from each other (a test module imported by another is
collected twice).
"""
from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from lensd.bus import protocol
from lensd.bus.session import Bus, BusError
from lensd.config import ZenohConfig, load_config
from lensd.core.chip import ChipNetwork
from lensd.core.events import EVENT_DTYPE
from lensd.core.network import LensNetwork, TrainConfig
from lensd.daemon.service import Daemon
from lensd.devices.sim import SimDevice, source_from_events
from lensd.io.eventfiles import read_events
from lensd.io.mapfile import Place, PlaceMap, Preprocessing
from lensd.maps import pipeline


def free_port() -> int:
    """A loopback TCP port that was free a moment ago (a random one: tests running side by
    side rarely pick the same)."""
    for _ in range(100):
        port = random.randint(20000, 60999)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def listening_peer(robot_id: str | None = None, attempts: int = 10):
    """``(bus, endpoint)``: a zenoh peer listening on a free loopback port (scouting and
    gossip off), retried on another port when the one picked was taken meanwhile."""
    for _ in range(attempts):
        ep = f"tcp/127.0.0.1:{free_port()}"
        try:
            return Bus.open(ZenohConfig(mode="peer", listen=(ep,), scouting=False, gossip=False), robot_id), ep
        except BusError:
            continue
    raise RuntimeError(f"no loopback port to listen on after {attempts} tries")


def _host_slowness() -> float:
    """How many times longer than on the machines the suite's waits were set on this host
    takes a fixed CPU workload (Python bytecode and numpy; the best of three), at least 1:
    about 1 on an idle 2-core x86-64 (0.021 s against the 0.025 s reference), more on a
    loaded one, about 10 under qemu-user emulation (tools/aarch64_check.py). Waits and
    bounds that are about the host's speed, not the behaviour under test, scale with it."""
    def work() -> float:
        t0 = time.perf_counter()
        x = 0
        for i in range(100_000):
            x += i * i % 7
        a = np.arange(40_000, dtype=np.float64)
        for _ in range(200):
            a = np.sqrt(a * a + 1.0)
        return time.perf_counter() - t0

    return max(1.0, min(work() for _ in range(3)) / 0.025)


HOST_SLOWNESS = _host_slowness()


def client(port: int) -> Bus:
    return Bus.open(ZenohConfig(mode="client", listen=(), connect=(f"tcp/127.0.0.1:{port}",), scouting=False))


def connect_when_up(port: int, timeout: float = 30.0, hang_s: float = 600.0) -> Bus:
    """A client of the daemon on ``port`` once it listens. For a daemon from start_daemon
    the wait is for its start, however slow the host (a start imports numpy, zenoh and, with
    the pose track, scipy: over 30 s on aarch64 under emulation): while it runs, up to
    ``hang_s`` (a hung start); it fails at once, with the daemon's output, if it exited.
    For any other port, ``timeout`` seconds."""
    t0 = time.monotonic()
    p = _STARTED.get(port)
    while True:
        try:
            return client(port)
        except Exception:
            if p is not None and p.poll() is not None:
                out = p.stdout.read().decode(errors="replace") if p.stdout else ""
                raise AssertionError(f"the daemon exited ({p.returncode}) before it listened:\n{out}") from None
            if time.monotonic() - t0 > (hang_s if p is not None else timeout):
                raise
            time.sleep(0.2)


def start_daemon(route_dir: Path, tmp: Path, robot="r1", port=None, extra=(), speed=10.0):
    port = port or free_port()
    maps = tmp / f"maps-{robot}"
    maps.mkdir(exist_ok=True)
    env = dict(os.environ, LENSD_CACHE_DIR=str(tmp / "cache"), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "lensd", "run", "--robot-id", robot, "--listen", f"tcp/127.0.0.1:{port}",
           "--no-scouting", "--map", str(route_dir / "a.lensmap"), "--map-dir", str(maps), "--device", "sim",
           "--source", "events", "--source-path", str(route_dir / "query.npz"), "--speed", str(speed), "--loop", *extra]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    _STARTED[port] = p
    return p, port, maps


_STARTED: dict[int, subprocess.Popen] = {}  # port -> the daemon start_daemon started on it


def teach_extra(tmp: Path, toml: str = "") -> tuple[str, ...]:
    """``lensd run`` arguments for a daemon that teaches into ``tmp/teach`` (never the host's
    /var/lib/lensd/teach): ``--allow-teach`` and a config file with ``teach_dir`` and
    ``toml``'s further sections."""
    cfg = tmp / "teach.toml"
    cfg.write_text(f'[map]\nteach_dir = "{tmp / "teach"}"\n{toml}')
    return ("--allow-teach", "--config", str(cfg))


def start_teaching_daemon(route_dir: Path, tmp: Path, toml: str = "", **kw):
    """:func:`start_daemon` with :func:`teach_extra`."""
    return start_daemon(route_dir, tmp, extra=teach_extra(tmp, toml), **kw)


def stop(p: subprocess.Popen) -> tuple[int, float, str]:
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    try:
        out, _ = p.communicate(timeout=10 * HOST_SLOWNESS)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
    return p.returncode, time.monotonic() - t0, out.decode(errors="replace")


class Collector:
    """One subscription, one list of (key, message); wait for conditions on it."""

    def __init__(self, bus: Bus, key: str):
        self.got: list = []
        bus.subscribe(key, lambda r: self.got.append((r.key, r.decode())))

    def wait(self, until, timeout: float = 30.0) -> bool:
        """Poll the messages until ``until(messages)``; ``timeout`` seconds on a host of
        the reference speed (scaled by :data:`HOST_SLOWNESS`)."""
        timeout *= HOST_SLOWNESS
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if until(list(self.got)):
                return True
            time.sleep(0.05)
        return False


def collect(bus: Bus, key: str, until, timeout: float = 30.0):
    c = Collector(bus, key)
    c.wait(until, timeout)
    return list(c.got)


def places(got):
    return [m for k, m in got if k.endswith("/place")]


def map_events(got):
    return [m for k, m in got if k.endswith("/map/event")]


#: the teach queryable of the robot ``start_daemon`` names r1
KEY = "lensd/r1/" + protocol.KEY_MAP_TEACH


def teach(bus, action, payload=None, **params):
    """One teach request and its decoded reply (or the error reason). The asker's timeout
    the daemon keeps to (default 5 s) scales with :data:`HOST_SLOWNESS`: on a slow host a
    request the loop reaches later was dropped, and the test then waited for its outcome."""
    wait = 5.0 * HOST_SLOWNESS
    if action != "status":
        params.setdefault("timeout", f"{wait:.1f}")
        wait = float(params["timeout"])
    replies = bus.get(KEY, params={"action": action, **params}, payload=payload, timeout=wait + 5.0)
    assert replies, f"no reply to teach {action}"
    r = replies[0]
    return r.decode(protocol.SCHEMA_TEACH) if r.ok else r.error_reason()


@contextlib.contextmanager
def live(route, tmp_path, *, robot="h1", overrides=None, factory=None):
    """A test bus listening first, then the daemon connecting to it: the test sees every
    message from the daemon's very first status on."""
    d, _ = route
    port = free_port()
    bus = Bus.open(ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), scouting=False))
    c = Collector(bus, f"lensd/{robot}/**")
    maps = tmp_path / "maps"
    maps.mkdir(exist_ok=True)
    cfg = load_config(None, {"robot_id": robot, "zenoh.listen": [f"tcp/127.0.0.1:{free_port()}"],
                             "zenoh.connect": [f"tcp/127.0.0.1:{port}"], "map.file": str(d / "a.lensmap"),
                             "map.dir": str(maps), "map.poll_s": 0.1, "zenoh.status_period_s": 0.5,
                             **(overrides or {})})
    ev = read_events(d / "query.npz")
    factory = factory or (lambda cfg: SimDevice(source_from_events(ev, loop=True, description="test"), speed=10.0))
    dmn = Daemon(cfg, device_factory=factory)
    errors: list[BaseException] = []

    def run():
        try:
            dmn.run()
        except BaseException as e:  # noqa: BLE001 - the test asserts there is none
            errors.append(e)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield dmn, bus, c, maps
    finally:
        dmn.stop_requested.set()
        th.join(timeout=10)
        bus.close()
    assert not th.is_alive(), "the daemon did not stop"
    assert not errors, errors


def synthetic_map(features=12, places=5, stride=8, thr=(40, 30), leak=0) -> PlaceMap:
    """A 100-input map on the default front end (80x80 ROI at (23,0), stride 8, pixel
    (3,3)) whose weights follow a formula, so any position can be checked by hand."""
    pre = Preprocessing()
    gw, gh = pre.input_shape
    f_i = np.add.outer(np.arange(features) * 7, np.arange(gw * gh) * 3)
    w_feat = ((f_i % 11) - 5).astype(np.int8)  # w_feat[f, i] = (7f + 3i) % 11 - 5
    p_f = np.add.outer(np.arange(places) * 5, np.arange(features) * 2)
    w_out = ((p_f % 13) - 6).astype(np.int8) * 9  # w_out[p, f] = 9 * ((5p + 2f) % 13 - 6)
    chip = ChipNetwork(w_feat, w_out, np.full(features, thr[0], np.int16), np.full(places, thr[1], np.int16),
                       vmin_feat=-thr[0], vmin_out=-thr[1], leak_feat=leak, leak_out=leak)
    net = LensNetwork(w_feat.astype(np.float32), w_out.astype(np.float32), np.ones(features, np.float32),
                      np.ones(places, np.float32))
    return PlaceMap(network=net, chip=chip, preprocessing=pre, places=[Place(i) for i in range(places)])


def sensor_events(seconds=3, rate=4000, seed=0, pre=Preprocessing()) -> np.ndarray:
    """Random events over the whole 128x128 sensor, both polarities; half of them on the
    selected pixels of ``pre`` (so the network has input), with a per-second pattern."""
    rng = np.random.default_rng(seed)
    n = seconds * rate
    ev = np.zeros(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, seconds * 1_000_000, n))
    ev["x"], ev["y"] = rng.integers(0, 128, n), rng.integers(0, 128, n)
    ev["p"] = rng.integers(0, 2, n)
    on = rng.random(n) < 0.5
    gw, gh = pre.input_shape
    pattern = rng.random((seconds, gw * gh)) ** 3
    for s in range(seconds):
        sel = on & (ev["t"] // 1_000_000 == s)
        i = rng.choice(gw * gh, int(sel.sum()), p=pattern[s] / pattern[s].sum())
        ev["x"][sel] = pre.roi_origin[0] + (i % gw) * pre.stride + pre.pixel[0]
        ev["y"][sel] = pre.roi_origin[1] + (i // gw) * pre.stride + pre.pixel[1]
    return ev


def sensor_map(seed=0, places=6):
    """A 100-input map for the default Speck front end (80x80 ROI, stride 8)."""
    rng = np.random.default_rng(seed)
    counts = rng.poisson(20 * rng.gamma(2.0, 0.5, (places, 100))).astype(float)
    return pipeline.make_map(counts, TrainConfig(), preprocessing=Preprocessing()), counts


def events_for(counts_per_bin: np.ndarray, pre: Preprocessing, seed=0) -> np.ndarray:
    """Sensor events at exactly the selected pixels, counts_per_bin[b, input] per 1 s bin."""
    rng = np.random.default_rng(seed)
    w, _ = pre.input_shape
    out = []
    for b, row in enumerate(counts_per_bin.astype(int)):
        idx = np.repeat(np.arange(len(row)), row)
        ev = np.zeros(len(idx), EVENT_DTYPE)
        ev["t"] = b * 1_000_000 + rng.integers(0, 1_000_000, len(idx))
        ev["x"] = pre.roi_origin[0] + (idx % w) * pre.stride + pre.pixel[0]
        ev["y"] = pre.roi_origin[1] + (idx // w) * pre.stride + pre.pixel[1]
        out.append(ev)
    ev = np.concatenate(out)
    return ev[np.argsort(ev["t"], kind="stable")]


def wait_until(cond, timeout: float = 5.0) -> bool:
    """Poll ``cond()`` every 10 ms for ``timeout`` seconds (scaled by :data:`HOST_SLOWNESS`);
    its last value."""
    end = time.monotonic() + timeout * HOST_SLOWNESS
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


def write_frame_pair(root: Path, places: int, queries: int, noise: float, seed: int) -> dict[str, Path]:
    """A tiny traverse pair of 7x7 8-bit PNG frames in ``root``: ``ref/`` (``places`` random
    frames), ``qry/`` (query q is reference q % places plus Gaussian noise of sd ``noise``) and
    ``gt.npy`` (queries x places). Returns the paths."""
    from lensd.io.frames import write_png_gray

    rng = np.random.default_rng(seed)
    ref = rng.integers(0, 256, (places, 7, 7))
    (root / "ref").mkdir()
    (root / "qry").mkdir()
    for i in range(places):
        write_png_gray(root / "ref" / f"images_{i:05d}.png", ref[i].astype(np.uint8))
    for q in range(queries):
        img = np.clip(ref[q % places] + rng.normal(0, noise, (7, 7)), 0, 255).round().astype(np.uint8)
        write_png_gray(root / "qry" / f"images_{q:05d}.png", img)
    gt = np.zeros((queries, places))
    gt[np.arange(queries), np.arange(queries) % places] = 1
    np.save(root / "gt.npy", gt)
    return {"root": root, "ref": root / "ref", "qry": root / "qry", "gt": root / "gt.npy"}
