#!/usr/bin/env python3
"""Benchmark the ROS 2 output: what one pose and one diagnostics message cost the daemon.

Times, per message, building and CDR-serialising it with rosbags, and the whole
``RosPublisher.publish_*`` call (CDR + attachment + zenoh put) on a loopback session with a
subscriber in this process; reports the time from put to the subscriber's callback and the
resident memory rosbags adds. The daemon publishes one pose per bin (1 s) and one
diagnostics message per status period (5 s), so anything under a millisecond is noise.

    python tools/bench_ros.py              # 2000 messages of each kind
    python tools/bench_ros.py -n 500 --json
"""
from __future__ import annotations

import argparse
import json
import random
import resource
import socket
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _port() -> int:
    for _ in range(100):
        p = random.randint(20000, 60999)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                continue
            return p
    raise RuntimeError("no free port")


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=2000)
    ap.add_argument("--distro", default="jazzy")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    rss0 = _rss_mb()
    t0 = time.perf_counter()
    from lensd.ros import formats as ros

    codec = ros.Codec(ros.load_typestore(a.distro), a.distro)
    import_s = time.perf_counter() - t0
    rss1 = _rss_mb()

    from lensd.bus.session import Bus
    from lensd.config import RosConfig, ZenohConfig

    status = {"state": "running", "device": {"backend": "sim", "name": "software Speck2f", "detail": "x"},
              "map": {"map_id": "eba230d5ddfee255", "places": 90, "shape": [100, 200, 90], "source": "demo"},
              "rates": {"bins_per_s": 1.0, "input_events_per_s": 18000.0, "output_spikes_per_s": 300.0},
              "counters": {"bins": 3600, "estimates": 3550, "no_estimates": 50, "maps_loaded": 1, "maps_rejected": 0, "errors": 0},
              "last_error": None, "uptime_s": 3600.0, "version": "0.1.0"}
    poses = [ros.PoseInput("tracking", time.time_ns(), x=float(i), y=0.5, cov_xy=[0.3, 0.0, 0.0, 0.3], heading=0.1,
                           heading_var=0.02) for i in range(a.n)]

    def per_call(fn) -> list[float]:
        out = []
        for i in range(a.n):
            t = time.perf_counter()
            fn(i)
            out.append((time.perf_counter() - t) * 1e6)
        return out

    enc_pose = per_call(lambda i: codec.pose_cdr(ros.pose_fields(poses[i]), "map"))
    enc_diag = per_call(lambda i: codec.diagnostics_cdr((1, 2), 0, "lensd: place recognition", "localising", "r1/sim",
                                                        ros.diagnostic_values(status)))

    ep = f"tcp/127.0.0.1:{_port()}"
    robot = Bus.open(ZenohConfig(mode="peer", listen=(ep,), scouting=False, gossip=False), "bench")
    other = Bus.open(ZenohConfig(mode="client", listen=(), connect=(ep,), scouting=False, gossip=False))
    try:
        pub = ros.RosPublisher(robot, RosConfig(enabled=True, distro=a.distro, domain_id=0), "bench", codec=codec, env={})
        sent: dict[int, float] = {}
        lat: list[float] = []
        done = threading.Event()

        def on_sample(s) -> None:
            seq = ros.parse_attachment(s.attachment.to_bytes())[0]
            t = sent.get(seq)
            if t is not None:
                lat.append((time.perf_counter() - t) * 1e6)
            if len(lat) >= a.n:
                done.set()

        sub = other.session.declare_subscriber(pub.plan.pose.key, on_sample)
        while not pub._pub_pose.matching_status.matching:
            time.sleep(0.01)

        put_pose = []
        for i in range(a.n):
            t = sent[i + 1] = time.perf_counter()
            pub.publish_pose(poses[i])
            put_pose.append((time.perf_counter() - t) * 1e6)
            time.sleep(0.0005)  # a steady stream, not one burst
        done.wait(10)
        put_diag = per_call(lambda i: pub.publish_diagnostics(status, time.time_ns()))
        sub.undeclare()
    finally:
        other.close()
        robot.close()

    rows = {
        "pose_cdr_us": enc_pose, "diagnostics_cdr_us": enc_diag,
        "publish_pose_us": put_pose,
        "publish_diagnostics_us": put_diag, "pose_put_to_subscriber_us": lat,
    }
    res = {k: {"p50": round(_pct(v, 0.5), 1), "p99": round(_pct(v, 0.99), 1)} for k, v in rows.items() if v}
    res["received"] = len(lat)
    res["sent"] = a.n
    res["pose_bytes"] = len(codec.pose_cdr(ros.pose_fields(poses[0]), "map"))
    res["rosbags_import_s"] = round(import_s, 2)
    res["rosbags_rss_mb"] = round(rss1 - rss0, 1)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
