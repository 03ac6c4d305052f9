"""What one host power reading costs (lensd/devices/hostpower.py).

    python tools/bench_hostpower.py [--root /sys] [--n 2000] [--json]

Without --root it builds fake sysfs trees of both layouts (the Nano's three-rail ina3221x
iio device and an Orin's three-channel ina3221 hwmon device) in a temporary directory and
times ``HostPower.read()`` on each: that is the Python and file-system cost, not the
INA3221's. On a Jetson, ``--root /sys`` times the real files, whose reads go to the I2C
monitor (the driver caches, per its update interval, so a read is expected to cost about as
much as a tmpfs read; not measured here: no Jetson).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from lensd.devices import hostpower  # noqa: E402


def time_reads(hp: hostpower.HostPower, n: int) -> dict:
    ts = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        hp.read()
        ts.append(time.perf_counter_ns() - t0)
    ts.sort()
    return {"rails": len(hp.rails), "reads": n, "p50_us": ts[n // 2] / 1e3, "p99_us": ts[int(n * 0.99)] / 1e3,
            "mean_us": statistics.fmean(ts) / 1e3}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", help="a real sysfs root (default: fake trees of both layouts)")
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out = {}
    if a.root:
        hp, what = hostpower.open_host_power(a.root)
        if hp is None:
            print(what, file=sys.stderr)
            return 1
        out[a.root] = time_reads(hp, a.n)
    else:
        from test_hostpower import nano_tree, orin_tree

        for name, make in (("nano iio (fake)", nano_tree), ("orin hwmon (fake)", orin_tree)):
            with tempfile.TemporaryDirectory() as d:
                make(Path(d))
                hp, _ = hostpower.open_host_power(d)
                t0 = time.perf_counter()
                hostpower.open_host_power(d)
                found_ms = (time.perf_counter() - t0) * 1e3
                out[name] = {**time_reads(hp, a.n), "discover_ms": round(found_ms, 3)}
    if a.json:
        print(json.dumps(out))
    else:
        for name, r in out.items():
            print(f"{name}: {r['rails']} rails, read p50 {r['p50_us']:.1f} us, p99 {r['p99_us']:.1f} us"
                  + (f", discovery {r['discover_ms']:.2f} ms" if "discover_ms" in r else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
