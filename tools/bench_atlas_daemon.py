#!/usr/bin/env python3
"""A long synthetic route as an atlas on the software Speck, through the daemon.

    nice -n 10 python tools/bench_atlas_daemon.py [--places 3600] [--segment-places 200]
        [--speed 40] [--starts 20] [--json]

The route: ``--places`` places (one a second: 3 600 = an hour of driving) of a 7 x 7 input
grid whose per-pixel event rates drift along the route (an AR(1) walk: neighbouring places
look alike, far ones differ), the query the same route driven at a varying pace (0.7-1.3
places per second) with Poisson counts; both become sensor events on a 128 x 128 sensor
(the map's stride-8 pixels), each bin's events in the 20 ms steps the chip numerics spread
them over. An atlas of template maps (``--segment-places``, overlap 2 L + 2) is trained on
the reference; the daemon runs it on the software Speck (``SimDevice``, ``--speed`` x real
time) over loopback zenoh; a subscriber collects the place messages. Reported: Recall@1
(+-3 places, the atlas-wide place) at L = 10 and L = 1 (matcher.sequence_length), bins lost
(seq and bin gaps), segment swaps, the host CPU the handovers cost (warming the incoming
segment), RSS over the run; then relocalisation: ``--starts`` daemons woken at random
points of the route: fraction relocalised correctly, seconds to the first correct place
(median, worst; device seconds = bins, at ``--wake-speed`` x real time so that the search's
own wall time counts about as on the robot), host CPU of the searches.

``--brisbane DATA`` runs the same on Brisbane instead (sunset2 as the map, sunset1's frames
as the query's sensor events, strict +-3 ground truth): 641 places as segments of
``--segment-places``, each calibrated on its own stretch of sunset2's events (the event
path: a frame-calibrated map misreads the chip's place-layer totals there); Brisbane's
frames are the paper's 7 x 7 selected pixels, each value the events of that pixel in that
second.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

TOL = 3


def route_counts(n: int, seed: int = 0, inputs: int = 49):
    rng = np.random.default_rng(seed)
    z = np.zeros((n, inputs))
    z[0] = rng.normal(size=inputs)
    for i in range(1, n):
        z[i] = 0.85 * z[i - 1] + 0.53 * rng.normal(size=inputs)
    return 6.0 * np.exp(0.6 * z)  # mean events per input per bin


def query_positions(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    pace = np.clip(1.0 + 0.3 * np.sin(np.arange(n) / 40.0) + 0.05 * rng.normal(size=n), 0.7, 1.3)
    s = np.concatenate([[0.0], np.cumsum(pace)])[:n]
    return s[s <= n - 1]


def events_from_counts(counts: np.ndarray, pre, seed: int = 2):
    """Sensor events whose front-end inputs are ``counts`` per bin, each in its chip step."""
    from lensd.core.chip import spread_counts
    from lensd.core.events import EVENT_DTYPE

    gw, gh = pre.input_shape
    c = np.asarray(counts, dtype=np.int64)
    per = spread_counts(c, 50)  # (50, N, I)
    k, b, i = np.nonzero(per)
    reps = per[k, b, i]
    k, b, i = np.repeat(k, reps), np.repeat(b, reps), np.repeat(i, reps)
    ev = np.zeros(len(k), EVENT_DTYPE)
    ev["t"] = b.astype(np.int64) * 1_000_000 + k * 20_000 + 10_000
    ev["x"] = pre.roi_origin[0] + (i % gw) * pre.stride + pre.pixel[0]
    ev["y"] = pre.roi_origin[1] + (i // gw) * pre.stride + pre.pixel[1]
    ev["p"] = 1
    return ev[np.argsort(ev["t"], kind="stable")]


def rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run(path, ev, *, robot, bins, speed, extra=None, sample_rss=False, timeout=None):
    from helpers import Collector, free_port

    from lensd.bus.session import Bus
    from lensd.config import ZenohConfig, load_config
    from lensd.daemon.service import Daemon
    from lensd.devices.sim import SimDevice, source_from_events

    port = free_port()
    bus = Bus.open(ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), scouting=False))
    c = Collector(bus, f"lensd/{robot}/**")
    cfg = load_config(None, {"robot_id": robot, "zenoh.listen": [f"tcp/127.0.0.1:{free_port()}"],
                             "zenoh.connect": [f"tcp/127.0.0.1:{port}"], "map.file": str(path),
                             "map.dir": "/nonexistent-lensd-bench", "track.enabled": True, **(extra or {})})
    dmn = Daemon(cfg, device_factory=lambda cfg: SimDevice(source_from_events(ev, loop=False, description="long"),
                                                           speed=speed))
    th = threading.Thread(target=dmn.run, daemon=True)
    c0 = time.process_time()
    th.start()
    rss = []
    t_end = time.monotonic() + (timeout or bins / speed * 3 + 60)
    while time.monotonic() < t_end:
        n = sum(k.endswith("/place") for k, _ in list(c.got))
        if n >= bins or not th.is_alive():
            break
        if sample_rss:
            rss.append(rss_mb())
        time.sleep(0.5)
    dmn.stop_requested.set()
    th.join(timeout=20)
    cpu = time.process_time() - c0
    bus.close()
    return dmn, list(c.got), rss, cpu


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--places", type=int, default=3600)
    p.add_argument("--segment-places", type=int, default=200)
    p.add_argument("--speed", type=float, default=40.0)
    p.add_argument("--starts", type=int, default=20)
    p.add_argument("--wake-speed", type=float, default=5.0,
                   help="speed of the wake-up runs: the search's wall time counts in device seconds")
    p.add_argument("--out", type=Path, default=Path("/tmp/lensd-bench-atlas"))
    p.add_argument("--brisbane", type=Path, default=None, metavar="DATA",
                   help="Brisbane from DATA (../shared/data) instead of the synthetic route")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    from lensd.io import atlas as atlasfile
    from lensd.io.mapfile import Place, Preprocessing
    from lensd.maps import atlas as core_atlas
    from lensd.maps import pipeline

    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pre = Preprocessing(sensor_size=(128, 128), roi_origin=(0, 0), roi_cut=(55, 55), stride=8, pixel=(3, 3))
    if a.brisbane is not None:
        sys.path.insert(0, str(ROOT / "tools"))
        from bench_brisbane import load_brisbane

        from lensd.core.metrics import tolerance_truth

        data = load_brisbane(a.brisbane)
        ref, qry = data.reference.astype(np.float64), np.rint(data.query).astype(np.int64)
        a.places = len(ref)
        wide = tolerance_truth(data.gt, TOL, "strict")

        def right(b: int, place: int) -> bool:
            return b < len(wide) and bool(wide[b, place])

        def has_truth(b: int) -> bool:  # sunset1 drives past the end of sunset2: those bins have no place
            return b < len(wide) and bool(wide[b].any())
    else:
        mean = route_counts(a.places)
        rng = np.random.default_rng(3)
        ref = rng.poisson(mean).astype(np.float64)
        sq = query_positions(a.places)
        lo = np.floor(sq).astype(int)
        fr = (sq - lo)[:, None]
        qmean = mean[lo] * (1 - fr) + mean[np.minimum(lo + 1, a.places - 1)] * fr
        qry = rng.poisson(qmean)
        truth = np.rint(sq).astype(int)

        def right(b: int, place: int) -> bool:
            return b < len(truth) and abs(place - truth[b]) <= TOL

        def has_truth(b: int) -> bool:
            return b < len(truth)
    L = 10

    def make(c, places):
        m = pipeline.make_map(c, places=places, model="template", sequence_length=L, preprocessing=pre)
        if a.brisbane is not None:  # calibrated on the map traverse's events, as train --events does
            from lensd.core.frontend import FrontEnd

            t, idx = FrontEnd.from_preprocessing(pre)(events_from_counts(np.rint(c).astype(np.int64), pre))
            pipeline.calibrate_events(m, t, idx, len(c))
        return m

    at = core_atlas.build_atlas(ref, make, segment_places=a.segment_places, overlap=core_atlas.default_overlap(L),
                                places=[Place(i) for i in range(a.places)])
    path = a.out / "long.lensatlas"
    atlasfile.save(at, path)
    ev = events_from_counts(qry, pre)
    out = {"places": a.places, "query_bins": len(qry), "segments": len(at.segments), "overlap": at.overlap,
           "atlas_bytes": path.stat().st_size, "build_s": round(time.perf_counter() - t0, 1), "runs": {}}
    print(f"route: {a.places} places, query {len(qry)} bins, {len(ev)} events; atlas {len(at.segments)} segments "
          f"of {a.segment_places} (overlap {at.overlap}), {out['atlas_bytes']} bytes, built in {out['build_s']} s",
          flush=True)
    for length in (10, 1):
        dmn, got, rss, cpu = run(path, ev, robot=f"long{length}", bins=len(qry) - 2, speed=a.speed,
                                 extra={"matcher.sequence_length": length}, sample_rss=True)
        places = [m for k, m in got if k.endswith("/place")]
        seq = [m["seq"] for m in places]
        bins = [m["bin"] for m in places]
        ok = [m for m in places if m["status"] == "ok" and has_truth(m["bin"])]
        correct = [right(m["bin"], m["atlas_place"]) for m in ok]
        rows = [m for m in places if m["bin"] >= length - 1 and has_truth(m["bin"])]
        r1 = sum(correct) / max(len(rows), 1)
        swaps = [m for k, m in got if k.endswith("/map/event") and m["event"] == "segment"]
        res = {"bins": len(places), "recall1": round(r1, 4),
               "seq_gaps": int(sum(b - a - 1 for a, b in zip(seq, seq[1:]))),
               "bin_gaps": int(sum(b - a - 1 for a, b in zip(bins, bins[1:]))),
               "segment_swaps": len(swaps), "swap_ms_max": round(max((m["swap_ms"] for m in swaps), default=0.0), 2),
               "handover_cpu_ms": dmn.counters.get("handover_cpu_ms", 0),
               "segment_waits": dmn.counters.get("segment_waits", 0),
               "rss_mb_first_last_max": [round(rss[0], 1), round(rss[-1], 1), round(max(rss), 1)] if rss else None,
               "process_cpu_s": round(cpu, 1)}
        out["runs"][length] = res
        print(f"L={length:2d}: {res['bins']} bins, Recall@1 {res['recall1']:.3f}, seq gaps {res['seq_gaps']}, bin gaps "
              f"{res['bin_gaps']}, {res['segment_swaps']} swaps (max {res['swap_ms_max']} ms, handover CPU "
              f"{res['handover_cpu_ms']} ms in all, waits {res['segment_waits']}), RSS first/last/max "
              f"{res['rss_mb_first_last_max']} MB, process CPU {res['process_cpu_s']} s", flush=True)
    # relocalisation: daemons woken at random points
    rr = []
    starts = np.random.default_rng(7).integers(30, min(len(qry), len(ref)) - 80, a.starts)
    for j, s0 in enumerate(starts):
        sub = ev[ev["t"] >= int(s0) * 1_000_000].copy()
        sub["t"] -= int(s0) * 1_000_000
        dmn, got, _, _ = run(path, sub, robot=f"wake{j}", bins=40, speed=a.wake_speed)
        places = [m for k, m in got if k.endswith("/place")]
        hit = next((m["bin"] + 1 for m in places if m["status"] == "ok" and right(m["bin"] + s0, m["atlas_place"])),
                   None)
        st = dmn.relocaliser.status()
        rr.append({"start": int(s0), "first_correct_s": hit, "found": st.get("best_segment"),
                   "cpu_s": st.get("cpu_s"), "tried": st.get("tried"), "of": st.get("of")})
    hits = [r["first_correct_s"] for r in rr if r["first_correct_s"] is not None]
    out["relocalisation"] = {"starts": len(rr), "relocalised": len(hits) / max(len(rr), 1),
                             "first_correct_s_median": float(np.median(hits)) if hits else None,
                             "first_correct_s_worst": int(max(hits)) if hits else None,
                             "cpu_s_median": float(np.median([r["cpu_s"] for r in rr])),
                             "cpu_s_worst": float(max(r["cpu_s"] for r in rr)), "runs": rr}
    r = out["relocalisation"]
    print(f"relocalisation, {r['starts']} wake-ups at random points: relocalised {r['relocalised']:.2f}, first correct "
          f"place after {r['first_correct_s_median']} s median, {r['first_correct_s_worst']} s worst (device s); "
          f"search CPU median {r['cpu_s_median']:.2f} s, worst {r['cpu_s_worst']:.2f} s", flush=True)
    if a.json:
        print(json.dumps(out, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
