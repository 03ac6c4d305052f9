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
import os
import sys
import time
from pathlib import Path

# one core, as the targets are stated: no BLAS thread pool behind the small matmuls
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from lensd.core.events import EVENT_DTYPE  # noqa: E402
from lensd.core.frontend import FrontEnd
from lensd.io.mapfile import Preprocessing  # noqa: E402

INPUT_EVENTS_PER_S = 500_000  # input-layer event rate the chip benchmark feeds
CHIP_SHAPES = {"49-63-641": (49, 63, 641), "100-200-256": (100, 200, 256)}


def _best_of(fn, repeat: int) -> float:
    """Best CPU time of ``repeat`` runs (process time: on a shared machine, wall time
    measures the neighbours too; the work here is single-threaded)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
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


def route_localisation(pair, tolerance: int = 2, lengths=(1, 4, 10)) -> dict:
    """Recall@1 on a synthetic route: LENS on the software Speck (the daemon's path:
    query events -> front end -> chip -> counts per bin -> online matcher) and SAD on the
    same bins' 10x10 event-count frames, tolerance +/- ``tolerance`` places."""
    from lensd.core import chip, matching, metrics
    from lensd.io import synth
    from lensd.io.mapfile import Preprocessing
    from lensd.maps import pipeline
    from lensd.maps.demo import train_route_map

    m = train_route_map(pair)
    fe = FrontEnd.from_preprocessing(Preprocessing())
    q = synth.input_frames(pair.query, pair.config, fe).reshape(-1, 100).astype(float)
    r = synth.input_frames(pair.reference, pair.config, fe).reshape(-1, 100).astype(float)
    truth = metrics.tolerance_truth(pair.ground_truth[: len(q), : len(r)], tolerance)
    t, idx = fe(pair.query.events)
    t0 = (int(pair.query.events["t"][0]) // 1_000_000) * 1_000_000
    counts = chip.run_events(m.chip, t - t0, idx, len(q)).astype(float)
    singles = {"lens": pipeline.scores(m, counts), "sad": matching.standardise_rows(-matching.sad_distance(q, r))}
    out = {"route_recall1_tolerance": tolerance, "route_chance_recall1": (2 * tolerance + 1) / len(r)}
    for name, single in singles.items():
        out[f"route_recall1_{name}"] = {
            str(L): pipeline.evaluate_sequence(single, truth, L, "online", ns=(1,))[0].recall[1] for L in lengths}
    # the map with its own matcher (template maps: flexible, gated on place-layer totals)
    out["route_map_kind"] = m.kind
    out["route_recall1_lens_own_matcher"] = {
        str(L): pipeline.evaluate_sequence(single_l, truth, L, matching.matcher_for_map(m, length=L), ns=(1,),
                                           activity=counts.sum(axis=1))[0].recall[1]
        for L in lengths for single_l in [singles["lens"]]}
    return out


def bench_route_generation(repeat: int = 1) -> dict:
    """The default synthetic route (both traverses), and what it produced."""
    from lensd.io.synth import RouteConfig, generate_route

    out: dict = {}

    def run() -> None:
        out["pair"] = generate_route(RouteConfig())

    best = _best_of(run, repeat)
    pair = out["pair"]
    ref, qry = pair.reference, pair.query
    return {
        **route_localisation(pair),
        "route_generation_s": best,
        "route_reference_places": ref.n_places,
        "route_query_places": qry.n_places,
        "route_reference_events_per_s": ref.events.size / (ref.duration_us * 1e-6),
        "route_query_events_per_s": qry.events.size / (qry.duration_us * 1e-6),
        "route_events": int(ref.events.size + qry.events.size),
    }


def _trained_chip_network(shape: tuple[int, int, int], counts_per_bin: float, seed: int = 0):
    """A chip network as lensd makes one: trained, then quantised for the input rate.

    Random int8 weights with a fixed small threshold (a tempting shortcut) make every
    neuron fire on every step, which no trained map does and which measures the cost of
    emitting spikes, not of running the network. So: train the float network on random
    place patterns at the stream's per-input event count, then :func:`quantize` it with
    those counts, exactly as ``lensd train`` does.
    """
    from lensd.core.chip import quantize
    from lensd.core.network import TrainConfig, train

    n_in, n_feat, n_out = shape
    rng = np.random.default_rng(seed)
    counts = rng.poisson(counts_per_bin * rng.gamma(2.0, 0.5, (n_out, n_in)))
    net = train(counts, TrainConfig(features=n_feat, seed=seed, epochs_feat=8, epochs_out=16))
    return quantize(net, counts)


def _preprocessing_for(n_in: int) -> Preprocessing:
    """The Speck front end for an input grid of n_in = s*s inputs: an 8s x 8s ROI, stride 8."""
    side = int(round(n_in**0.5))
    return Preprocessing(roi_origin=(23, 0), roi_cut=(23 + 8 * side - 1, 8 * side - 1), stride=8, pixel=(3, 3))


def bench_chip(duration_s: float = 4.0, repeat: int = 3) -> dict:
    """Software-Speck real-time factor (stream seconds per wall second) per network shape.

    The input is a 128x128 sensor stream at ``INPUT_EVENTS_PER_S`` going through the full
    front end (hot-pixel filter, polarity merge, ROI, stride-8 selection) and the software
    Speck, in 100 ms chunks as the daemon's sim device feeds it.
    """
    from lensd.core.chip import SoftSpeck

    factors: dict[str, float] = {}
    spikes: dict[str, float] = {}
    n = int(INPUT_EVENTS_PER_S * duration_s)
    ev = uniform_events(n, rate_per_s=INPUT_EVENTS_PER_S, seed=3)
    for name, shape in CHIP_SHAPES.items():
        fe_hot = FrontEnd.from_preprocessing(
            Preprocessing(**{**_preprocessing_for(shape[0]).__dict__, "hot_pixel_hz": 2000.0}))
        per_input = INPUT_EVENTS_PER_S / (128 * 128)  # events per selected pixel per second
        net = _trained_chip_network(shape, per_input)
        bounds = np.searchsorted(ev["t"], np.arange(0, int(duration_s * 1e6) + 100_000, 100_000))
        out = {}

        def run() -> None:
            sp = SoftSpeck(net)
            total = 0
            for a, b in zip(bounds[:-1], bounds[1:]):
                t, idx = fe_hot(ev[a:b], duration_us=1_000_000)
                total += len(sp.feed(t, idx))
            out["spikes"] = total

        best = _best_of(run, repeat)
        factors[name] = duration_s / best
        spikes[name] = out["spikes"] / duration_s
    return {"chip_realtime_factor": factors, "input_events_per_s": INPUT_EVENTS_PER_S,
            "chip_output_spikes_per_s": spikes}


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
    if results.get("route_recall1_lens") is not None:
        for name, label in (("lens", "LENS diagonal"), ("lens_own_matcher", f"LENS {results['route_map_kind']} map's own"),
                            ("sad", "SAD diagonal")):
            rr = results[f"route_recall1_{name}"]
            rows.append((f"route Recall@1 {label}", "  ".join(f"L{k} {v:.3f}" for k, v in rr.items()),
                         f"tolerance ±{results['route_recall1_tolerance']}, chance {results['route_chance_recall1']:.3f}"))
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
        keys = ("frontend_events_per_s", "chip_realtime_factor", "input_events_per_s", "route_generation_s",
                "route_recall1_lens", "route_recall1_lens_own_matcher", "route_map_kind", "route_recall1_sad",
                "route_chance_recall1")
        print(json.dumps({k: results[k] for k in keys if k in results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
