#!/usr/bin/env python3
"""Accuracy across routes: every map kind x matcher, and SAD with each matcher.

    nice -n 10 python tools/bench_accuracy.py [--quick] [--json] [--seeds N] [--first-seed S] [--data DIR] [--routes a,b]

Routes: Brisbane Event VPR forward (sunset2 map -> sunset1 queries) and reverse (sunset1
map -> sunset2 queries, ground truth transposed), tolerance +/-3 places, strict; the
synthetic street (:mod:`lensd.io.synth`, 90 s) over route seeds and query driving profiles
(``random`` = the default, ``steady``, ``stop-and-go``, ``speed-change``), tolerance +/-2.
Methods: ``stdp`` (the paper's network, chip numerics; Brisbane 49-63-641 as the paper,
synthetic as many features as fit), ``template`` (:mod:`lensd.core.models`, chip numerics) and
``SAD`` (pixels); matchers ``diagonal`` (the paper's, online), ``flexible``
(:class:`lensd.core.matching.FlexibleMatcher` with its online speed prior, gate from each
method's own map traverse: place layer spike totals for the models, pixel totals for SAD)
and ``flex-c1`` (the same with round 1's fixed step cost 1.0, for comparison). Recall@1 at L = 1, 4, 10, 30
(synthetic: up to half the query length). Synthetic rows are means over the seeds.
Also measured: the flexible matcher's time per bin at 641 places, L = 30.

Synthetic routes are generated once and cached (``$LENSD_CACHE_DIR`` or ~/.cache/lensd).
``--quick``: one synthetic seed, no reverse Brisbane. Brisbane rows are skipped with a
message where ``../shared/data`` is absent.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DEFAULT_DATA = ROOT.parent / "shared" / "data"
LENGTHS = (1, 4, 10, 30)
PROFILES = ("random", "steady", "stop-and-go", "speed-change")
METHODS = ("SAD", "stdp", "template")
MATCHERS = ("diagonal", "flexible", "flex-c1")  # flex-c1: round 1's fixed step cost 1.0
SYNTH_SECONDS = 90.0


def synthetic_route(seed: int, profile: str) -> dict:
    """(reference counts, query counts, ground truth) of one synthetic route, cached."""
    from lensd.core.frontend import FrontEnd
    from lensd.io import synth
    from lensd.io.mapfile import Preprocessing
    from lensd.maps import demo

    cfg = synth.RouteConfig(seed=seed, duration_s=SYNTH_SECONDS, query_profile=profile)
    key = hashlib.sha256(json.dumps(cfg.to_json(), sort_keys=True).encode()).hexdigest()[:16]
    path = demo.cache_dir() / "bench-accuracy" / f"{profile}-{seed}-{key}.npz"
    if path.is_file():
        f = np.load(path)
        return {k: f[k] for k in f.files}
    pair = synth.generate_route(cfg)
    pre = Preprocessing(sensor_size=tuple(cfg.sensor_size))
    fe = FrontEnd.from_preprocessing(pre)
    out = {"ref": synth.input_frames(pair.reference, cfg, fe).reshape(pair.reference.n_places, -1),
           "query": synth.input_frames(pair.query, cfg, fe).reshape(pair.query.n_places, -1),
           "gt": pair.ground_truth}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **out)
    return out


def brisbane(data_dir: Path, reverse: bool) -> dict:
    from lensd.io import dataset

    d = data_dir / "brisbane-event-vpr"
    r = dataset.load_frames(d / "sunset2", d / "sunset2.csv").reshape(641, -1).astype(np.float64)
    q = dataset.load_frames(d / "sunset1", d / "sunset1.csv").reshape(724, -1).astype(np.float64)
    gt = np.load(d / "ground_truth_sunset2_sunset1.npy")
    return {"ref": q, "query": r, "gt": gt.T} if reverse else {"ref": r, "query": q, "gt": gt}


def build_map(method: str, ref: np.ndarray, brisbane_route: bool, seed: int = 0):
    from lensd.core.chip import max_features
    from lensd.core.network import TrainConfig
    from lensd.io.mapfile import Preprocessing
    from lensd.maps import pipeline

    if method == "template":
        return pipeline.make_map(ref, model="template")
    if brisbane_route:  # as bench_brisbane: the paper's 49-63-641, frames 0..255
        return pipeline.make_map(ref, TrainConfig(features=63, seed=seed), input_scale=1.0 / 255.0)
    pre = Preprocessing(sensor_size=(128, 128))  # as the demo map
    return pipeline.make_map(ref, TrainConfig(seed=seed, features=max_features(ref.shape[1], len(ref), pre)),
                             preprocessing=pre)


def evaluate_route(route: dict, tolerance: int, lengths, brisbane_route: bool, seed: int = 0) -> dict:
    """method -> matcher -> L -> Recall@1 for one route."""
    from lensd.core import matching, metrics
    from lensd.maps import pipeline

    ref, query = route["ref"].astype(np.float64), route["query"].astype(np.float64)
    truth = metrics.tolerance_truth(route["gt"], tolerance, "strict")
    res: dict = {}
    for method in METHODS:
        if method == "SAD":
            single = matching.standardise_rows(-matching.sad_distance(query, ref))
            act = query.sum(axis=1)
            gate, usable = matching.activity_gate(ref.sum(axis=1))
            make = {"diagonal": lambda L: matching.OnlineMatcher(len(ref), L),
                    "flexible": lambda L: matching.FlexibleMatcher(len(ref), L, gate=gate, usable=usable),
                    "flex-c1": lambda L: matching.FlexibleMatcher(len(ref), L, gate=gate, usable=usable, step_cost=1.0)}
        else:
            m = build_map(method, ref, brisbane_route, seed)
            resp = pipeline.responses(m, query, "chip")
            single = pipeline.scores(m, resp, "chip")
            act = resp.sum(axis=1)
            make = {k: (lambda L, k=k: matching.matcher_for_map(m, kind=k, length=L)) for k in ("diagonal", "flexible")}
            make["flex-c1"] = lambda L: matching.matcher_for_map(m, kind="flexible", length=L, step_cost=1.0)
        res[method] = {}
        for mt in MATCHERS:
            res[method][mt] = {}
            for L in lengths:
                ev = pipeline.evaluate_sequence(single, truth, L, make[mt](L), ns=(1,), activity=act)[0]
                res[method][mt][L] = float(ev.recall[1])
    return res


def matcher_time(places: int = 641, length: int = 30, bins: int = 200, step_cost=None) -> float:
    """Milliseconds per bin of the flexible matcher (push + decide; default: speed prior)."""
    from lensd.core.matching import FlexibleMatcher

    rng = np.random.default_rng(0)
    s = rng.normal(size=(bins, places))
    mt = FlexibleMatcher(places, length, step_cost=step_cost)
    for row in s[:length]:
        mt.push(row)
    t0 = time.perf_counter()
    for row in s[length:]:
        mt.push(row, activity=1.0)
    return (time.perf_counter() - t0) / (bins - length) * 1e3


def mean_of(results: list[dict]) -> dict:
    out: dict = {}
    for method in METHODS:
        out[method] = {}
        for mt in MATCHERS:
            ls = sorted(set.intersection(*(set(r[method][mt]) for r in results)))
            out[method][mt] = {L: float(np.mean([r[method][mt][L] for r in results])) for L in ls}
    return out


def format_table(table: dict[str, dict]) -> str:
    head = f"{'route':22s} {'method':9s} {'matcher':9s}" + "".join(f"{'L=' + str(L):>7s}" for L in LENGTHS)
    lines = [head, "-" * len(head)]
    for route, res in table.items():
        for method in METHODS:
            for mt in MATCHERS:
                vals = res[method][mt]
                lines.append(f"{route:22s} {method:9s} {mt:9s}" +
                             "".join(f"{vals[L]:7.3f}" if L in vals else f"{'-':>7s}" for L in LENGTHS))
    return "\n".join(lines)


def verdict(table: dict[str, dict]) -> list[str]:
    """Where template + flexible falls short of SAD-flexible or of today's LENS (stdp, diagonal)."""
    short = []
    for route, res in table.items():
        ours = res["template"]["flexible"]
        for L, v in ours.items():
            for other in (("SAD", "flexible"), ("stdp", "diagonal")):
                o = res[other[0]][other[1]].get(L)
                if o is not None and v < o - 1e-9:
                    short.append(f"{route} L={L}: template+flexible {v:.3f} < {other[0]}+{other[1]} {o:.3f}")
    return short


ROUTES = ("brisbane-forward", "brisbane-reverse") + tuple(f"synth-{p}" for p in PROFILES)


def run(data_dir: Path, quick: bool, seeds: int, out=print, routes=None, first_seed: int = 0) -> dict:
    """``routes``: names from :data:`ROUTES` to measure (None: all)."""
    t0 = time.perf_counter()
    want = (lambda name: True) if not routes else (lambda name: name in routes)
    table: dict[str, dict] = {}
    notes = []
    if (data_dir / "brisbane-event-vpr").is_dir():
        for name, rev in (("brisbane-forward", False), ("brisbane-reverse", True)):
            if (quick and rev) or not want(name):
                continue
            table[name] = evaluate_route(brisbane(data_dir, rev), 3, LENGTHS, True)
            out(f"{name}: done ({time.perf_counter() - t0:.0f} s)")
    else:
        notes.append(f"Brisbane skipped: {data_dir / 'brisbane-event-vpr'} absent")
    for profile in PROFILES:
        if not want(f"synth-{profile}"):
            continue
        per_seed = []
        for seed in range(first_seed, first_seed + (1 if quick else seeds)):
            route = synthetic_route(seed, profile)
            lengths = [L for L in LENGTHS if L <= len(route["query"]) // 2]
            per_seed.append(evaluate_route(route, 2, lengths, False, seed))
        table[f"synth-{profile} (x{len(per_seed)})"] = mean_of(per_seed)
        out(f"synth-{profile}: done ({time.perf_counter() - t0:.0f} s)")
    ms = min(matcher_time() for _ in range(3))  # best of 3: the machine is shared
    ms_fixed = min(matcher_time(step_cost=1.0) for _ in range(3))
    out("")
    out("Recall@1 (Brisbane: tolerance ±3 places; synthetic: ±2, mean over route seeds); chip numerics")
    out(format_table(table))
    out(f"flexible matcher: {ms:.3f} ms per bin at 641 places, L = 30 (fixed cost: {ms_fixed:.3f} ms; best of 3 runs)")
    short = verdict(table)
    out("template + flexible vs SAD + flexible and stdp + diagonal: " +
        ("at least both everywhere" if not short else f"short in {len(short)} cells:"))
    for s in short:
        out("  " + s)
    for n in notes:
        out(n)
    out(f"total {time.perf_counter() - t0:.0f} s")
    return {"table": {r: {m: {k: {str(L): round(v, 4) for L, v in d.items()} for k, d in res[m].items()} for m in res}
                      for r, res in table.items()},
            "flexible_ms_per_bin_641_L30": round(ms, 4), "flex_c1_ms_per_bin_641_L30": round(ms_fixed, 4), "short": short, "notes": notes}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--quick", action="store_true", help="one synthetic seed, forward Brisbane only")
    ap.add_argument("--seeds", type=int, default=3, help="synthetic route seeds per profile (default 3)")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="the first synthetic route seed (default 0; designs were chosen on 0-2, so e.g. 3 gives "
                         "routes they were not chosen on)")
    ap.add_argument("--json", action="store_true", help="print all figures as one JSON object on the last line")
    ap.add_argument("--routes", default="", help="comma-separated routes to measure (default all): " + ", ".join(ROUTES))
    a = ap.parse_args(argv)
    routes = [r.strip() for r in a.routes.split(",") if r.strip()]
    bad = [r for r in routes if r not in ROUTES]
    if bad:
        print(f"bench_accuracy: unknown route(s) {', '.join(bad)}; known: {', '.join(ROUTES)}", file=sys.stderr)
        return 2
    if a.seeds < 1:
        print("bench_accuracy: --seeds must be >= 1", file=sys.stderr)
        return 2
    result = run(a.data, a.quick, a.seeds, routes=routes or None, first_seed=a.first_seed)
    if a.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
