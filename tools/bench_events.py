#!/usr/bin/env python3
"""Benchmark the event path: front end, synthetic route, software Speck.

Prints a table; with ``--json`` the last line is one JSON object::

    {"frontend_events_per_s": F,
     "chip_realtime_factor": {"49-63-641": A, "100-200-256": B},
     "input_events_per_s": 500000,
     "route_generation_s": G}

One function per measurement, each single-threaded, best of ``--repeat`` runs.  A
measurement whose code is not there yet (the software Speck) reports null.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from lensd.events import EVENT_DTYPE, FrontEnd  # noqa: E402
from lensd.mapfile import Preprocessing  # noqa: E402

INPUT_EVENTS_PER_S = 500_000  # input-layer event rate the chip benchmark feeds
CHIP_SHAPES = {"49-63-641": (49, 63, 641), "100-200-256": (100, 200, 256)}


def _best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def uniform_events(n: int, sensor=(128, 128), rate_per_s: float = 500_000.0, seed: int = 0) -> np.ndarray:
    """n uniform random sensor events, sorted, at ``rate_per_s`` over the whole sensor."""
    rng = np.random.default_rng(seed)
    ev = np.empty(n, EVENT_DTYPE)
    ev["t"] = np.sort(rng.integers(0, int(n / rate_per_s * 1e6) + 1, n))
    ev["x"] = rng.integers(0, sensor[0], n)
    ev["y"] = rng.integers(0, sensor[1], n)
    ev["p"] = rng.integers(0, 2, n)
    return ev


def bench_frontend(n_events: int = 20_000_000, repeat: int = 3) -> dict:
    """Full chain on n events: hot-pixel filter, polarity merge, ROI, selection, 1 s bins."""
    ev = uniform_events(n_events)
    fe = FrontEnd.from_preprocessing(Preprocessing(hot_pixel_hz=1000.0))
    frames = fe.frames(ev, 1_000_000, t0=0)  # warm-up, and a sanity check
    assert frames.sum() > 0
    best = _best_of(lambda: fe.frames(ev, 1_000_000, t0=0), repeat)
    return {"frontend_events_per_s": n_events / best, "frontend_events": n_events, "frontend_s": best}


def bench_route_generation(repeat: int = 1) -> dict:
    """The default synthetic route (both traverses), and what it produced."""
    from lensd.synth import RouteConfig, generate_route

    out: dict = {}

    def run() -> None:
        out["pair"] = generate_route(RouteConfig())

    best = _best_of(run, repeat)
    pair = out["pair"]
    ref, qry = pair.reference, pair.query
    return {
        "route_generation_s": best,
        "route_reference_places": ref.n_places,
        "route_query_places": qry.n_places,
        "route_reference_events_per_s": ref.events.size / (ref.duration_us * 1e-6),
        "route_query_events_per_s": qry.events.size / (qry.duration_us * 1e-6),
        "route_events": int(ref.events.size + qry.events.size),
    }


def _random_chip_network(shape: tuple[int, int, int], seed: int = 0):
    from lensd.chip import ChipNetwork

    n_in, n_feat, n_out = shape
    rng = np.random.default_rng(seed)
    return ChipNetwork(
        w_feat=rng.integers(-8, 9, (n_feat, n_in)).astype(np.int8),
        w_out=rng.integers(-8, 9, (n_out, n_feat)).astype(np.int8),
        thr_feat=np.full(n_feat, 40, np.int16),
        thr_out=np.full(n_out, 40, np.int16),
    )


def _run_soft_speck(speck_cls, net, t: np.ndarray, idx: np.ndarray) -> None:
    # ---- LEAD: the software Speck is written elsewhere; keep this in step with its API ----
    # As of writing: SoftSpeck(chip_network) and .feed(t_us, input_index) -> output spikes,
    # fed the whole input stream in one call (its default 10 ms step and 1 ms tick).
    speck = speck_cls(net)
    speck.feed(t, idx)
    # -------------------------------------------------------------------------------------


def bench_chip(duration_s: float = 2.0, repeat: int = 3) -> dict:
    """Software-Speck real-time factor (stream seconds per wall second) per network shape.

    Null for every shape while ``lensd.chip`` has no ``SoftSpeck``.
    """
    try:
        from lensd.chip import SoftSpeck  # type: ignore[attr-defined]
    except ImportError:
        return {"chip_realtime_factor": {k: None for k in CHIP_SHAPES}, "input_events_per_s": INPUT_EVENTS_PER_S}
    factors: dict[str, float | None] = {}
    rng = np.random.default_rng(1)
    n = int(INPUT_EVENTS_PER_S * duration_s)
    t = np.sort(rng.integers(0, int(duration_s * 1e6), n)).astype(np.int64)
    for name, shape in CHIP_SHAPES.items():
        net = _random_chip_network(shape)
        idx = rng.integers(0, shape[0], n).astype(np.int32)
        try:
            best = _best_of(lambda: _run_soft_speck(SoftSpeck, net, t, idx), repeat)
        except Exception as e:  # API not what _run_soft_speck assumes: report, go on
            print(f"software Speck {name}: {type(e).__name__}: {e} (adapt _run_soft_speck)", file=sys.stderr)
            factors[name] = None
            continue
        factors[name] = duration_s / best
    return {"chip_realtime_factor": factors, "input_events_per_s": INPUT_EVENTS_PER_S}


def _table(results: dict) -> str:
    rows = [
        ("front end (full chain)", f"{results['frontend_events_per_s'] / 1e6:8.1f} M events/s",
         f"{results['frontend_events'] / 1e6:.0f}M events in {results['frontend_s']:.2f} s"),
    ]
    for name, f in results["chip_realtime_factor"].items():
        rows.append((f"software Speck {name}", "       n/a" if f is None else f"{f:8.2f} x real time",
                     f"{results['input_events_per_s']} input events/s"))
    if results.get("route_generation_s") is not None:
        rows.append(("default route generation", f"{results['route_generation_s']:8.2f} s",
                     f"{results['route_reference_places']}+{results['route_query_places']} places, "
                     f"{results['route_reference_events_per_s'] / 1e3:.0f}k/"
                     f"{results['route_query_events_per_s'] / 1e3:.0f}k events/s"))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{a:<{width}}  {b:<22}  {c}" for a, b, c in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    ap.add_argument("--events", type=int, default=20_000_000, help="front-end benchmark size")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-route", action="store_true", help="skip the (~15 s) route generation")
    args = ap.parse_args(argv)

    results: dict = {}
    results.update(bench_frontend(args.events, args.repeat))
    results.update(bench_chip(repeat=args.repeat))
    if args.skip_route:
        results["route_generation_s"] = None
    else:
        results.update(bench_route_generation())
    print(_table(results))
    if args.json:
        keys = ("frontend_events_per_s", "chip_realtime_factor", "input_events_per_s", "route_generation_s")
        print(json.dumps({k: results[k] for k in keys}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
