#!/usr/bin/env python3
"""Accuracy across routes: every map kind x matcher, SAD with each matcher, and the default's gap.

    nice -n 10 python tools/bench_accuracy.py [--quick] [--json] [--seeds N] [--first-seed S] [--data DIR]
        [--routes a,b] [--durations 100,180]

Routes: Brisbane Event VPR forward (sunset2 map -> sunset1 queries) and reverse (sunset1
map -> sunset2 queries, ground truth transposed), tolerance +/-3 places, strict; the
synthetic street (:mod:`lensd.io.synth`) over route seeds, query driving profiles
(``random``, ``steady``, ``stop-and-go``, ``speed-change``, ``steady-hard`` = the teach pace
repeated with low single-bin confidence, ``legged`` = the pace oscillating with a gait plus
jitter, ``changed`` = the teach pace through a street that changed between the drives: objects
moved, facades relit, windows lit or dark) and durations (100 s ~ 100 places, and 180 s), tolerance +/-2.
Methods: ``stdp`` (the paper's network, chip numerics; Brisbane 49-63-641 as the paper,
synthetic as many features as fit), ``template`` (:mod:`lensd.core.models`, chip numerics) and
``SAD`` (pixels); matchers ``diagonal`` (the paper's, online), ``flexible``
(:class:`lensd.core.matching.FlexibleMatcher` with its online speed prior) and ``paced``
(:class:`lensd.core.matching.PacedMatcher`), the gate from each method's own map traverse
(place-layer spike totals for the models, pixel totals for SAD). Recall@1 at L = 1, 2, 4, 8,
10, 15, 30 (synthetic: up to half the query length). Synthetic rows are means over the seeds.
Per route: the best alternative in each L among {stdp, template} x {diagonal, flexible} and
SAD x {diagonal, flexible}, the default's (:data:`DEFAULT`) gap to it, and one summary
line, the worst gap over every cell of every route. Also measured: each matcher's time
per bin at 641 places, L = 30.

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

from lensd.io.synth import QUERY_PROFILES  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data"
LENGTHS = (1, 2, 4, 8, 10, 15, 30)
#: Every query driving profile the synthetic street has.
PROFILES = QUERY_PROFILES
METHODS = ("SAD", "stdp", "template")
MATCHERS = ("diagonal", "flexible", "paced")
#: The product's default (what ``lensd train`` makes, with the map's own matcher) and the
#: alternatives it must not fall behind in any cell.
DEFAULT = ("template", "paced")
ALTERNATIVES = tuple((m, k) for m in METHODS for k in ("diagonal", "flexible"))
#: Synthetic route durations (s; one place per second): short (~100 places, as a small indoor
#: route) and long.
SYNTH_SECONDS = (100.0, 180.0)


def synthetic_route(seed: int, profile: str, seconds: float = SYNTH_SECONDS[0]) -> dict:
    """(reference counts, query counts, ground truth) of one synthetic route, cached."""
    from lensd.core.frontend import FrontEnd
    from lensd.io import synth
    from lensd.io.mapfile import Preprocessing
    from lensd.maps import demo

    cfg = synth.RouteConfig(seed=seed, duration_s=float(seconds), query_profile=profile)
    key = hashlib.sha256(json.dumps(cfg.to_json(), sort_keys=True).encode()).hexdigest()[:16]
    path = demo.cache_dir() / "bench-accuracy" / f"{profile}-{seed}-{int(seconds)}s-{key}.npz"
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
                    "paced": lambda L: matching.PacedMatcher(len(ref), L, gate=gate, usable=usable)}
        else:
            m = build_map(method, ref, brisbane_route, seed)
            resp = pipeline.responses(m, query, "chip")
            single = pipeline.scores(m, resp, "chip")
            act = resp.sum(axis=1)
            make = {k: (lambda L, k=k: matching.matcher_for_map(m, kind=k, length=L)) for k in MATCHERS}
        res[method] = {}
        for mt in MATCHERS:
            res[method][mt] = {}
            for L in lengths:
                ev = pipeline.evaluate_sequence(single, truth, L, make[mt](L), ns=(1,), activity=act)[0]
                res[method][mt][L] = float(ev.recall[1])
    return res


def matcher_time(kind: str = "paced", places: int = 641, length: int = 30, bins: int = 200) -> float:
    """Milliseconds per bin of an online matcher (push + decide), random scores."""
    from lensd.core import matching

    rng = np.random.default_rng(0)
    s = rng.normal(size=(bins, places))
    mt = {"paced": matching.PacedMatcher, "flexible": matching.FlexibleMatcher,
          "diagonal": matching.OnlineMatcher}[kind](places, length)
    for row in s[:length]:
        mt.push(row)
    t0 = time.perf_counter()
    for row in s[length:]:
        mt.push(row, activity=1.0)
    return (time.perf_counter() - t0) / (bins - length) * 1e3


def mean_of(results: list[dict]) -> dict:
    out: dict = {}
    for method in results[0]:
        out[method] = {}
        for mt in results[0][method]:
            ls = sorted(set.intersection(*(set(r[method][mt]) for r in results)))
            out[method][mt] = {L: float(np.mean([r[method][mt][L] for r in results])) for L in ls}
    return out


def gaps(res: dict) -> dict:
    """L -> (default's Recall@1, best alternative's, its name, default - best)."""
    ours = res[DEFAULT[0]][DEFAULT[1]]
    out = {}
    for L, v in ours.items():
        cands = [(res[m][k][L], f"{m}+{k}") for m, k in ALTERNATIVES if L in res.get(m, {}).get(k, {})]
        best, name = max(cands)
        out[L] = (v, best, name, v - best)
    return out


def format_table(table: dict[str, dict]) -> str:
    head = f"{'route':28s} {'method':9s} {'matcher':9s}" + "".join(f"{'L=' + str(L):>7s}" for L in LENGTHS)
    lines = [head, "-" * len(head)]
    for route, res in table.items():
        for method in res:
            for mt in res[method]:
                vals = res[method][mt]
                mark = " *" if (method, mt) == DEFAULT else ""
                lines.append(f"{route:28s} {method:9s} {mt + mark:9s}" +
                             "".join(f"{vals[L]:7.3f}" if L in vals else f"{'-':>7s}" for L in LENGTHS))
        g = gaps(res)
        lines.append(f"{route:28s} {'best alt':19s}" + "".join(f"{g[L][1]:7.3f}" if L in g else f"{'-':>7s}" for L in LENGTHS))
        lines.append(f"{route:28s} {'gap':19s}" + "".join(f"{g[L][3]:+7.3f}" if L in g else f"{'-':>7s}" for L in LENGTHS))
    return "\n".join(lines)


def worst_gap(table: dict[str, dict]):
    """(gap, route, L, default, best, best's name) of the worst cell over every route."""
    cells = [(g[3], route, L, g[0], g[1], g[2]) for route, res in table.items() for L, g in gaps(res).items()]
    return min(cells) if cells else None


ROUTES = ("brisbane-forward", "brisbane-reverse") + tuple(f"synth-{p}" for p in PROFILES)


def run(data_dir: Path, quick: bool, seeds: int, out=print, routes=None, first_seed: int = 0,
        durations=SYNTH_SECONDS) -> dict:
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
    for seconds in durations:
        for profile in PROFILES:
            if not want(f"synth-{profile}"):
                continue
            per_seed = []
            for seed in range(first_seed, first_seed + (1 if quick else seeds)):
                route = synthetic_route(seed, profile, seconds)
                lengths = [L for L in LENGTHS if L <= len(route["query"]) // 2]
                per_seed.append(evaluate_route(route, 2, lengths, False, seed))
            name = f"synth-{profile}/{int(seconds)}s (x{len(per_seed)})"
            table[name] = mean_of(per_seed)
            out(f"{name}: done ({time.perf_counter() - t0:.0f} s)")
    ms = {k: min(matcher_time(k) for _ in range(3)) for k in MATCHERS}  # best of 3: the machine is shared
    out("")
    out("Recall@1 (Brisbane: tolerance ±3 places; synthetic: ±2, mean over route seeds); chip numerics; "
        f"* = the default ({DEFAULT[0]} map, {DEFAULT[1]} matcher); best alt = the best of "
        + ", ".join(f"{m}+{k}" for m, k in ALTERNATIVES))
    out(format_table(table))
    out("matcher ms per bin at 641 places, L = 30 (best of 3 runs): " + ", ".join(f"{k} {v:.3f}" for k, v in ms.items()))
    w = worst_gap(table)
    if w is not None:
        out(f"worst gap, default - best alternative, over every cell: {w[0]:+.3f} ({w[1]} L={w[2]}: "
            f"{w[3]:.3f} vs {w[5]} {w[4]:.3f})")
    for n in notes:
        out(n)
    out(f"total {time.perf_counter() - t0:.0f} s")
    return {"table": {r: {m: {k: {str(L): round(v, 4) for L, v in d.items()} for k, d in res[m].items()} for m in res}
                      for r, res in table.items()},
            "gaps": {r: {str(L): round(g[3], 4) for L, g in gaps(res).items()} for r, res in table.items()},
            "worst_gap": None if w is None else {"gap": round(w[0], 4), "route": w[1], "L": w[2]},
            "ms_per_bin_641_L30": {k: round(v, 4) for k, v in ms.items()}, "notes": notes}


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
    ap.add_argument("--durations", default=",".join(str(int(x)) for x in SYNTH_SECONDS),
                    help="synthetic route durations in s, comma-separated (default %(default)s)")
    a = ap.parse_args(argv)
    routes = [r.strip() for r in a.routes.split(",") if r.strip()]
    bad = [r for r in routes if r not in ROUTES]
    if bad:
        print(f"bench_accuracy: unknown route(s) {', '.join(bad)}; known: {', '.join(ROUTES)}", file=sys.stderr)
        return 2
    if a.seeds < 1:
        print("bench_accuracy: --seeds must be >= 1", file=sys.stderr)
        return 2
    durations = tuple(float(x) for x in a.durations.split(",") if x.strip())
    result = run(a.data, a.quick, a.seeds, routes=routes or None, first_seed=a.first_seed, durations=durations)
    if a.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
