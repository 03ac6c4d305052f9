#!/usr/bin/env python3
"""Benchmark the daemon: bin-close -> subscriber latency, CPU share, RSS, map swap time.

Runs ``lensd run`` as a subprocess on the software Speck (a synthetic route, looped) on
loopback, subscribes in this process, and after the run prints a table; ``--json`` prints
one JSON object on the last line. Targets: p99 latency < 5 ms, RSS < 150 MB, and the
daemon's own work (everything but the software chip) < 2 % of a core at real-time pace.

    python tools/bench_daemon.py                # 60 s of sim at 10x, then 20 s at 1x
    python tools/bench_daemon.py --seconds 20 --realtime-seconds 10 --json
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lensd.bus.session import Bus  # noqa: E402
from lensd.config import ZenohConfig  # noqa: E402
from lensd.io import (
    mapfile,
    synth,  # noqa: E402
)
from lensd.io.eventfiles import write_events_npz  # noqa: E402
from lensd.maps.demo import train_route_map  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run(workdir: Path, speed: float, seconds: float, swaps: int) -> dict:
    port = free_port()
    maps = workdir / f"maps-{speed:g}"
    maps.mkdir()
    env = dict(os.environ, LENSD_CACHE_DIR=str(workdir / "cache"))
    cmd = [sys.executable, "-m", "lensd", "run", "--robot-id", "bench", "--listen", f"tcp/127.0.0.1:{port}",
           "--no-scouting", "--device", "sim", "--source", "events", "--source-path", str(workdir / "query.npz"),
           "--loop", "--map", str(workdir / "a.lensmap"), "--map-dir", str(maps), "--speed", str(speed)]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lat, inside, events, statuses = [], [], [], []
    try:
        t0 = time.monotonic()
        while True:
            try:
                bus = Bus.open(ZenohConfig(mode="client", listen=(), connect=(f"tcp/127.0.0.1:{port}",), scouting=False))
                break
            except Exception:
                if time.monotonic() - t0 > 30:
                    raise
                time.sleep(0.2)
        with bus:
            def on_place(r):
                now = time.monotonic()
                m = r.decode()
                if m.get("closed_mono"):
                    lat.append((now - m["closed_mono"]) * 1000)
                    inside.append((m["mono"] - m["closed_mono"]) * 1000)

            bus.subscribe("lensd/bench/place", on_place)
            bus.subscribe("lensd/bench/map/event", lambda r: events.append(r.decode()))
            bus.subscribe("lensd/bench/status", lambda r: statuses.append(r.decode()))
            time.sleep(2.0)  # warm-up: map loaded, first bins out
            lat.clear()
            inside.clear()
            first = bus.get("lensd/bench/status", timeout=3)
            cpu0 = first[0].decode().get("cpu", {}) if first else {}
            c0, w0 = proc_cpu_s(p.pid), time.monotonic()
            rss = []
            for i in range(int(seconds)):
                time.sleep(1.0)
                rss.append(proc_rss_mb(p.pid))
                if swaps and i % max(1, int(seconds) // swaps) == 0 and i > 0:
                    name = "a.lensmap" if (i // max(1, int(seconds) // swaps)) % 2 == 0 else "b.lensmap"
                    tmp = maps / f".{i}.tmp"
                    shutil.copy(workdir / name, tmp)
                    os.replace(tmp, maps / f"m{i}.lensmap")
            wall = time.monotonic() - w0
            cpu = (proc_cpu_s(p.pid) - c0) / wall
            st = bus.get("lensd/bench/status", timeout=3)
            status = st[0].decode() if st else (statuses[-1] if statuses else {})
            cpu1 = status.get("cpu", {})
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=10)
    dev = (cpu1.get("device_s", 0.0) - cpu0.get("device_s", 0.0)) / wall
    own = max(cpu - dev, 0.0)  # everything but the software chip: matcher, bus, loop
    swap = [e["swap_ms"] for e in events if e.get("event") == "loaded" and e.get("swap_ms") is not None]
    return {
        "speed": speed,
        "seconds": seconds,
        "places": len(lat),
        "latency_ms_p50": float(np.percentile(lat, 50)) if lat else None,
        "latency_ms_p99": float(np.percentile(lat, 99)) if lat else None,
        "in_daemon_ms_p50": float(np.percentile(inside, 50)) if inside else None,
        "in_daemon_ms_p99": float(np.percentile(inside, 99)) if inside else None,
        "cpu_share": cpu,
        "cpu_share_own": own,
        "cpu_share_device": dev,
        "rss_mb_max": max(rss) if rss else None,
        "swap_ms": swap,
    }


def main() -> int:
    from lensd.daemon.log import configure_logging

    configure_logging("warning", "console", stream=sys.stderr)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="measured wall seconds at --speed")
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--realtime-seconds", type=float, default=20.0, help="measured wall seconds at 1x (0 = skip)")
    ap.add_argument("--swaps", type=int, default=4)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        w = Path(d)
        pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=30.0))
        mapfile.save(train_route_map(pair), w / "a.lensmap")
        mapfile.save(train_route_map(pair, seed=1), w / "b.lensmap")
        write_events_npz(w / "query.npz", pair.query.events)
        rows = [run(w, a.speed, a.seconds, a.swaps)]
        if a.realtime_seconds > 0:
            rows.append(run(w, 1.0, a.realtime_seconds, 0))
    print(f"{'speed':>6s} {'places':>7s} {'p50 ms':>8s} {'p99 ms':>8s} {'CPU':>7s} {'own CPU':>8s} {'chip CPU':>9s} {'RSS MB':>7s} {'daemon p50/p99 ms':>18s}  swap ms")
    for r in rows:
        sw = ", ".join(f"{x:.1f}" for x in r["swap_ms"]) or "-"
        print(f"{r['speed']:6g} {r['places']:7d} {r['latency_ms_p50'] or float('nan'):8.2f} {r['latency_ms_p99'] or float('nan'):8.2f} "
              f"{100 * r['cpu_share']:6.1f}% {100 * r['cpu_share_own']:7.2f}% {100 * (r['cpu_share_device'] or 0):8.2f}% "
              f"{r['rss_mb_max'] or float('nan'):7.1f} {r['in_daemon_ms_p50'] or float('nan'):8.2f}/{r['in_daemon_ms_p99'] or float('nan'):<9.2f}  {sw}")
    if a.json:
        print(json.dumps({"runs": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
