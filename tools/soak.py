#!/usr/bin/env python3
"""Soak the daemon: hours of driving at 100x with everything that happens to a robot.

Runs ``lensd run`` as a subprocess on the software Speck (the default synthetic demo route,
looped) at ``--speed`` (100x) for ``--minutes``, in zenoh peer mode listening on its own
loopback port and connected to a separate zenoh **router process** on another port. While
it runs:

* maps are swapped, alternately by rename into the watched map directory and by
  ``lensd map push`` (``map.allow_remote_load = true``), two maps taking turns;
* SIGHUP reloads the configuration, whose ``matcher.top_k`` changes each time;
* the router is killed (SIGKILL) and restarted on the same port;
* a slow subscriber (a separate process that sleeps in its callback, slower than the bins
  arrive) is attached to the daemon the whole time.

Measured: bins lost (gaps in place ``seq`` and ``bin`` seen by a subscriber connected to
the daemon directly), what a subscriber connected through the router misses and how fast
it recovers after each restart, RSS over time (sampled from /proc), bin close -> subscriber
latency p50/p99 (``closed_mono`` in the place body), map events, the daemon's error counter
and its exit code on SIGTERM. The last line is ready for the README; ``--json`` adds one
JSON object.

    python tools/soak.py --minutes 10
    python tools/soak.py --minutes 60 --json      # ~4 days of driving at 100x
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROBOT = "soak"
ROUTER_CODE = """
import sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", '["%s"]')
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
print("router up", flush=True)
while True:
    time.sleep(3600)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def client_bus(endpoint: str, timeout: float = 30.0):
    from lensd.bus.session import Bus
    from lensd.config import ZenohConfig

    t0 = time.monotonic()
    while True:
        try:
            return Bus.open(ZenohConfig(mode="client", listen=(), connect=(endpoint,), scouting=False))
        except Exception:
            if time.monotonic() - t0 > timeout:
                raise
            time.sleep(0.2)


@dataclasses.dataclass
class PlaceLog:
    """What one subscriber saw of the place stream."""

    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    n: int = 0
    last_seq: int | None = None
    last_bin: int | None = None
    seq_gaps: int = 0  # messages missing between two received ones
    bin_gaps: int = 0
    bin_resets: int = 0  # bin number went back (not a loss)
    daemon_skips: int = 0  # bins skipped with the message sequence unbroken: lost by the daemon
    missing_seq: set = dataclasses.field(default_factory=set)  # messages dropped on the way
    gap_list: list = dataclasses.field(default_factory=list)
    latency_ms: list = dataclasses.field(default_factory=list)
    arrivals: list = dataclasses.field(default_factory=list)  # monotonic times
    statuses: collections.Counter = dataclasses.field(default_factory=collections.Counter)

    def add(self, m: dict) -> None:
        now = time.monotonic()
        with self.lock:
            self.n += 1
            self.arrivals.append(now)
            self.statuses[m.get("status")] += 1
            seq, b = m.get("seq"), m.get("bin")
            if self.last_seq is not None and seq > self.last_seq + 1:
                self.seq_gaps += seq - self.last_seq - 1
                self.missing_seq.update(range(self.last_seq + 1, min(seq, self.last_seq + 100_001)))
                self.gap_list.append((now, "seq", self.last_seq, seq))
            if self.last_bin is not None:
                if b > self.last_bin + 1 and seq == self.last_seq + 1:
                    self.daemon_skips += b - self.last_bin - 1
                if b > self.last_bin + 1:
                    self.bin_gaps += b - self.last_bin - 1
                    self.gap_list.append((now, "bin", self.last_bin, b))
                elif b <= self.last_bin:
                    self.bin_resets += 1
            self.last_seq, self.last_bin = seq, b
            if m.get("closed_mono"):
                self.latency_ms.append((now - m["closed_mono"]) * 1000)


def slow_subscriber(endpoint: str, delay_ms: float, report: Path) -> int:
    """The slow subscriber process: sleeps ``delay_ms`` in every callback."""
    got = [0]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with client_bus(endpoint) as bus:
        def on(r):
            got[0] += 1
            time.sleep(delay_ms / 1000)

        bus.subscribe(f"lensd/{ROBOT}/**", on)
        while not stop.wait(1.0):
            report.write_text(str(got[0]))
    report.write_text(str(got[0]))
    return 0


def write_config(path: Path, *, port: int, router_port: int, maps: Path, speed: float, top_k: int) -> None:
    text = f"""robot_id = "{ROBOT}"
[device]
backend = "sim"
[device.sim]
source = "synthetic"
speed = {speed}
[map]
dir = "{maps}"
allow_remote_load = true
poll_s = 0.5
[matcher]
top_k = {top_k}
[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:{port}"]
connect = ["tcp/127.0.0.1:{router_port}"]
scouting = false
status_period_s = 1.0
"""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def make_maps(work: Path) -> tuple[Path, Path]:
    """The demo map the daemon starts with, and a second one (other sequence length)."""
    from lensd.io import mapfile
    from lensd.maps import demo

    mp, _ = demo.demo_assets()
    a = mapfile.load(mp)
    b = dataclasses.replace(a, matching={**a.matching, "sequence_length": a.sequence_length + 2},
                            source=a.source + " (soak variant)")
    pa, pb = work / "a.lensmap", work / "b.lensmap"
    mapfile.save(a, pa)
    mapfile.save(b, pb)
    return pa, pb


def soak(a) -> dict:
    from lensd.daemon.log import configure_logging

    configure_logging("warning", "console", stream=sys.stderr)
    work = Path(tempfile.mkdtemp(prefix="lensd-soak-"))
    maps = work / "maps"
    maps.mkdir()
    port, rport = free_port(), free_port()
    cfgp = work / "soak.toml"
    top_k = [5]
    write_config(cfgp, port=port, router_port=rport, maps=maps, speed=a.speed, top_k=top_k[0])
    print(f"soak: work dir {work}, daemon tcp/127.0.0.1:{port}, router tcp/127.0.0.1:{rport}", file=sys.stderr)
    map_a, map_b = make_maps(work)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    router_log = open(work / "router.log", "ab")

    def start_router():
        return subprocess.Popen([sys.executable, "-c", ROUTER_CODE % f"tcp/127.0.0.1:{rport}"], env=env,
                                stdout=router_log, stderr=router_log)

    router = start_router()
    daemon_log = open(work / "daemon.log", "wb")
    daemon = subprocess.Popen([sys.executable, "-m", "lensd", "run", "--config", str(cfgp)], env=env,
                              stdout=daemon_log, stderr=subprocess.STDOUT)
    slow_report = work / "slow.count"
    slow = None if a.slow_delay_ms <= 0 else subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--slow-subscriber", f"tcp/127.0.0.1:{port}",
         "--delay-ms", str(a.slow_delay_ms), "--report", str(slow_report)], env=env,
        stdout=subprocess.DEVNULL, stderr=router_log)
    direct, routed = PlaceLog(), PlaceLog()
    map_events: collections.Counter = collections.Counter()
    statuses: list[dict] = []
    rss: list[tuple[float, float]] = []
    restarts: list[dict] = []
    pushes = collections.Counter()
    renames = hups = 0
    rc = None
    timeline: list[tuple[float, str]] = []
    t0 = time.monotonic()
    try:
        bus_d = client_bus(f"tcp/127.0.0.1:{port}", timeout=120)
        bus_r = client_bus(f"tcp/127.0.0.1:{rport}", timeout=60)
        with bus_d, bus_r:
            bus_d.subscribe(f"lensd/{ROBOT}/place", lambda r: direct.add(r.decode()))
            bus_r.subscribe(f"lensd/{ROBOT}/place", lambda r: routed.add(r.decode()))
            bus_d.subscribe(f"lensd/{ROBOT}/map/event", lambda r: map_events.update([r.decode().get("event")]))
            bus_d.subscribe(f"lensd/{ROBOT}/status", lambda r: statuses.append(r.decode()))
            t_wait = time.monotonic()
            while direct.n < 5:
                if daemon.poll() is not None:
                    raise SystemExit(f"soak: the daemon exited with {daemon.returncode} before its first place "
                                     f"(see {work / 'daemon.log'})")
                if time.monotonic() - t_wait > 180:
                    raise SystemExit("soak: no place message within 180 s")
                time.sleep(0.2)
            t0 = time.monotonic()
            end = t0 + a.minutes * 60
            def first(every):  # an interval of 0 turns that disturbance off
                return t0 + every if every > 0 else float("inf")

            nxt = {"swap": first(a.swap_every), "push": first(a.push_every), "hup": first(a.hup_every),
                   "router": first(a.router_every), "rss": t0}
            timeline.append((0.0, "start"))
            k = 0
            while time.monotonic() < end:
                now = time.monotonic()
                if daemon.poll() is not None:
                    break
                if now >= nxt["rss"]:
                    rss.append((now - t0, rss_mb(daemon.pid)))
                    nxt["rss"] += a.rss_every
                if now >= nxt["swap"]:
                    k += 1
                    tmp = maps / f".swap-{k}.tmp"
                    tmp.write_bytes((map_a if k % 2 else map_b).read_bytes())
                    os.replace(tmp, maps / f"swap-{k:05d}.lensmap")
                    for old in sorted(maps.glob("swap-*.lensmap"))[:-3]:
                        old.unlink()  # a map directory that is tidied while watched
                    renames += 1
                    timeline.append((now - t0, "rename"))
                    nxt["swap"] += a.swap_every
                if now >= nxt["push"]:
                    k += 1
                    r = subprocess.run([sys.executable, "-m", "lensd", "map", "push", str(map_a if k % 2 else map_b), ROBOT,
                                        "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "10"], env=env,
                                       capture_output=True, text=True, timeout=60)
                    pushes["ok" if r.returncode == 0 else f"rc {r.returncode}: {r.stdout.strip()[-80:]}"] += 1
                    timeline.append((now - t0, "push"))
                    nxt["push"] += a.push_every
                if now >= nxt["hup"]:
                    top_k[0] = 3 if top_k[0] == 5 else 5
                    write_config(cfgp, port=port, router_port=rport, maps=maps, speed=a.speed, top_k=top_k[0])
                    daemon.send_signal(signal.SIGHUP)
                    hups += 1
                    timeline.append((now - t0, "sighup"))
                    nxt["hup"] += a.hup_every
                if now >= nxt["router"]:
                    router.kill()
                    router.wait()
                    t_kill = time.monotonic()
                    timeline.append((t_kill - t0, "router killed"))
                    time.sleep(a.router_down_s)
                    router = start_router()
                    t_up = time.monotonic()
                    timeline.append((t_up - t0, "router restarted"))
                    n_before = routed.n
                    back = None
                    while time.monotonic() - t_up < 60:
                        if routed.n > n_before:
                            back = routed.arrivals[-1] - t_up
                            break
                        time.sleep(0.05)
                    restarts.append({"down_s": round(t_up - t_kill, 2), "recovered_s": None if back is None else round(back, 2)})
                    nxt["router"] += a.router_every
                time.sleep(0.05)
            elapsed = time.monotonic() - t0
            rss.append((elapsed, rss_mb(daemon.pid)))
            st = bus_d.get(f"lensd/{ROBOT}/status", timeout=3)
            final_status = st[0].decode() if st else (statuses[-1] if statuses else {})
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            try:
                rc = daemon.wait(timeout=30)
            except subprocess.TimeoutExpired:
                daemon.kill()
                rc = "killed after 30 s"
        else:
            rc = f"died early: {daemon.returncode}"
        if slow is not None:
            slow.send_signal(signal.SIGTERM)
            try:
                slow.wait(timeout=10)
            except subprocess.TimeoutExpired:
                slow.kill()
        router.kill()
        router.wait()
    lat = np.array(direct.latency_ms[50:]) if len(direct.latency_ms) > 50 else np.array(direct.latency_ms)
    r_t = np.array([t for t, _ in rss])
    r_v = np.array([v for _, v in rss])
    # the trend over the second half: the first minutes fill allocator arenas and zenoh's
    # buffers once (a step, not a leak); a leak shows as a slope that stays
    late = r_t >= r_t.max() / 2 if len(r_t) else r_t
    slope = float(np.polyfit(r_t[late] / 3600, r_v[late], 1)[0]) if late.sum() >= 3 else float("nan")
    slow_got = int(slow_report.read_text()) if slow_report.exists() else None
    bins = direct.n
    out = {
        "minutes": round(elapsed / 60, 2),
        "speed": a.speed,
        "driving_hours": round(direct.n / 3600, 1),  # 1 s bins the daemon actually closed
        "bins_direct": bins,
        "bins_due": int(elapsed * a.speed),  # 1 s bins of device time the wall clock asked for
        "last_bin": direct.last_bin,
        "bins_lost_seq": direct.seq_gaps,
        "bins_lost_bin": direct.bin_gaps,
        "bin_resets": direct.bin_resets,
        "bins_skipped_by_daemon": direct.daemon_skips,
        "dropped_in_transport": direct.seq_gaps,
        "dropped_for_both_subscribers": len(direct.missing_seq & routed.missing_seq),
        "gaps": [_attribute(g, t0, timeline) for g in direct.gap_list[:30]],
        "place_status": dict(direct.statuses),
        "bins_via_router": routed.n,
        "missed_via_router": routed.seq_gaps,
        "router_restarts": restarts,
        "slow_subscriber_messages": slow_got,
        "renames": renames,
        "pushes": dict(pushes),
        "hups": hups,
        "map_events": dict(map_events),
        "rss_mb": {"first": round(float(r_v[0]), 1) if len(r_v) else None, "max": round(float(r_v.max()), 1) if len(r_v) else None,
                   "last": round(float(r_v[-1]), 1) if len(r_v) else None, "slope_mb_per_h": round(slope, 2)},
        "rss_series": [(round(t), round(v, 1)) for t, v in rss],
        "latency_ms": {"p50": round(float(np.percentile(lat, 50)), 2) if lat.size else None,
                       "p99": round(float(np.percentile(lat, 99)), 2) if lat.size else None,
                       "max": round(float(lat.max()), 2) if lat.size else None},
        "daemon_errors": (final_status.get("counters") or {}).get("errors"),
        "last_error": final_status.get("last_error"),
        "exit_code": rc,
        "work_dir": str(work),
    }
    return out


def _attribute(gap: tuple, t0: float, timeline: list[tuple[float, str]]) -> dict:
    """A gap, with the disturbance that came last before it (and how long before)."""
    t, what, a, b = gap
    rel = t - t0
    before = [(rel - te, name) for te, name in timeline if te <= rel + 0.05]
    ago, name = min(before) if before else (None, None)
    return {"at_s": round(rel, 2), "field": what, "from": a, "to": b,
            "after": name, "after_s": None if ago is None else round(ago, 2)}


def readme_line(r: dict, minutes_arg: float) -> str:
    rec = [x["recovered_s"] for x in r["router_restarts"] if x["recovered_s"] is not None]
    never = sum(1 for x in r["router_restarts"] if x["recovered_s"] is None)
    rec_txt = (f"back in {min(rec):.1f}-{max(rec):.1f} s" if rec else "") + (f", {never} never" if never else "")
    pushed = sum(r["pushes"].values())
    pushed_ok = r["pushes"].get("ok", 0)
    ev = r["map_events"]
    return (
        f"Soak — `python tools/soak.py --minutes {minutes_arg:g}` ({r['speed']:g}x asked for {r['minutes']:g} min; "
        f"{r['bins_direct']} bins = {r['driving_hours']:g} h of driving, "
        f"{100 * r['bins_direct'] / max(r['bins_due'], 1):.0f} % of the pace asked for): {r['bins_skipped_by_daemon']} bins skipped by "
        f"the daemon, {r['dropped_in_transport']} place messages dropped in transport (seq gaps at a direct "
        f"subscriber); {r['renames']} map swaps by rename + {pushed} by push ({pushed_ok} acknowledged; map events "
        f"{ev.get('loaded', 0)} loaded, {ev.get('rejected', 0)} rejected), {r['hups']} SIGHUPs, "
        f"{len(r['router_restarts'])} router restarts (via-router subscriber {rec_txt or 'n/a'}), a slow subscriber "
        f"attached throughout; RSS {r['rss_mb']['first']} -> {r['rss_mb']['last']} MB (max {r['rss_mb']['max']}, "
        f"second-half slope {r['rss_mb']['slope_mb_per_h']:+.1f} MB/h); bin close -> subscriber p50 {r['latency_ms']['p50']} ms, "
        f"p99 {r['latency_ms']['p99']} ms; daemon errors {r['daemon_errors']}, exit {r['exit_code']} on SIGTERM."
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0, help="measured wall minutes (default 10)")
    ap.add_argument("--speed", type=float, default=100.0, help="times real time (default 100)")
    ap.add_argument("--swap-every", type=float, default=20.0, help="s between swaps by rename into the map dir")
    ap.add_argument("--push-every", type=float, default=45.0, help="s between 'lensd map push'")
    ap.add_argument("--hup-every", type=float, default=30.0, help="s between SIGHUPs (matcher.top_k changes)")
    ap.add_argument("--router-every", type=float, default=90.0, help="s between router restarts")
    ap.add_argument("--router-down-s", type=float, default=3.0, help="how long the router stays down")
    ap.add_argument("--slow-delay-ms", type=float, default=40.0, help="the slow subscriber's sleep per message")
    ap.add_argument("--rss-every", type=float, default=10.0, help="s between RSS samples")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--slow-subscriber", metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--delay-ms", type=float, default=40.0, help=argparse.SUPPRESS)
    ap.add_argument("--report", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.slow_subscriber:
        return slow_subscriber(a.slow_subscriber, a.delay_ms, a.report)
    r = soak(a)
    print(f"bins {r['bins_direct']} direct / {r['bins_via_router']} via router (device time due: {r['bins_due']} bins); lost (direct): seq {r['bins_lost_seq']}, "
          f"bin {r['bins_lost_bin']}; bin resets {r['bin_resets']}; statuses {r['place_status']}")
    print(f"bins skipped by the daemon (bin gap, seq unbroken): {r['bins_skipped_by_daemon']}; place messages dropped "
          f"in transport (seq gaps): {r['dropped_in_transport']}, {r['dropped_for_both_subscribers']} of them missed by the "
          f"via-router subscriber too (dropped at the daemon's zenoh tx)")
    print(f"router restarts {r['router_restarts']}; missed via router {r['missed_via_router']}; "
          f"slow subscriber got {r['slow_subscriber_messages']}")
    print(f"map swaps: {r['renames']} renames, pushes {r['pushes']}, events {r['map_events']}; SIGHUPs {r['hups']}")
    print(f"RSS MB over time (s, MB): {r['rss_series']}")
    for g in r["gaps"]:
        print(f"  gap at {g['at_s']} s: {g['field']} {g['from']} -> {g['to']}, {g['after_s']} s after {g['after']}")
    print(f"RSS {r['rss_mb']}; latency ms {r['latency_ms']}; daemon errors {r['daemon_errors']} "
          f"(last: {r['last_error']}); exit {r['exit_code']}")
    if a.json:
        print(json.dumps({k: v for k, v in r.items() if k != "rss_series"}))
    print(readme_line(r, a.minutes))
    return 0 if r["bins_skipped_by_daemon"] == 0 and r["exit_code"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
