#!/usr/bin/env python3
"""Benchmark map extension (teach and repeat): teach the first part of a route, extend with the rest.

    python tools/bench_teach.py [--data DIR] [--seeds N] [--split F] [--model stdp|template|both]
                                [--json] [--skip-brisbane]

For each route, per seed:

* **full**: a map trained on the whole reference traverse (the full retrain);
* **part**: a map trained on its first ``--split`` (default 0.5) of places only;
* **extended**: ``part`` extended with the rest (:func:`lensd.maps.pipeline.extend_map`: the
  feature layer and the old places stay bit-identical, only the new places' output neurons
  are trained, then recalibrated), twice: recalibrated on both drives (the earlier drive
  at hand, as a robot that keeps its teach recordings has it; timed) and on the new drive
  only (the new places' statistics over the earlier drive estimated).

Queries are split by where they truly are: *old* queries have their true reference place
among the first part's places, *new* ones among the rest. Reported: Recall@1 of *part* and
*extended* on old queries (the change extension causes there) beside *full* on them (what
the new places' competition alone costs a map of the whole route), of *full* and *extended* on
new queries (extension against a full retrain), and the wall time of the full retrain
against the extension (and of the network training alone within each). Each map's own
online matcher (:func:`lensd.core.matching.matcher_for_map`: the diagonal one for ``stdp``, the
flexible one gated by the map's ``place_activity`` for ``template``), chip numerics.
``--model``: the map kind (``both``, the default, runs each; ``template`` is
deterministic, so it runs one seed).

Routes: the synthetic route (``lensd.io.synth``, default 180 s, seed 0; events through the
software Speck front end and chip, places every 1 s; tolerance ±2 places) and Brisbane
Event VPR sunset2 -> sunset1 (49-63-641, frames, tolerance ±3 places, strict), read from
``../shared/data`` (or ``--data``), skipped with a note when absent.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from lensd.core import matching, metrics
from lensd.core.events import slice_time  # noqa: E402
from lensd.core.network import TrainConfig  # noqa: E402
from lensd.io import synth
from lensd.io.mapfile import Place, Preprocessing  # noqa: E402
from lensd.maps import pipeline
from lensd.teach import build as teach  # noqa: E402

DEFAULT_DATA = ROOT.parent / "shared" / "data"


def recall1(m, resp, truth, length, rows):
    single = pipeline.scores(m, resp, "chip")
    seq = pipeline.sequence_scores(single, length, matching.matcher_for_map(m, length=length), resp.sum(axis=1))
    best = seq.argmax(axis=1)
    ok = truth[np.arange(len(best)), best]
    sel = rows.copy()
    sel[: length - 1] = False  # the matcher's warm-up
    return float(ok[sel].mean()) if sel.any() else float("nan")


def split_rows(gt, n_old):
    """Queries whose (nearest) true reference place is old / new."""
    has = gt.any(axis=1)
    first = np.argmax(gt > 0, axis=1)
    return has & (first < n_old), has & (first >= n_old)


def synthetic(seeds, split, seconds, model="stdp"):
    pair = synth.generate_route(synth.RouteConfig(seed=0, duration_s=seconds))
    ref, qry = pair.reference, pair.query
    n = ref.n_places
    n_old = int(round(n * split))
    cut = n_old * 1_000_000
    pre = Preprocessing()
    length = 4
    truth = metrics.tolerance_truth(pair.ground_truth, 2, "strict")
    old_rows, new_rows = split_rows(pair.ground_truth, n_old)
    q_drive = teach.read_drive(qry.events, pre)
    out = []
    for seed in range(seeds):
        cfg = TrainConfig(seed=seed)
        t0 = time.perf_counter()
        full, _ = teach.build_map(ref.events, pre=pre, sequence_length=length, cfg=cfg, model=model)
        t_full = time.perf_counter() - t0
        part, _ = teach.build_map(np.array(slice_time(ref.events, 0, cut)), pre=pre, sequence_length=length, cfg=cfg,
                                  model=model, **({"features": full.shape[1]} if model == "stdp" else {}))
        rest = np.array(slice_time(ref.events, cut, 1 << 62))
        t0 = time.perf_counter()
        ext, _ = teach.extend(part, rest, earlier=[np.array(slice_time(ref.events, 0, cut))], experiences="off")
        t_ext = time.perf_counter() - t0
        est, _ = teach.extend(part, rest, earlier=None, experiences="off")
        old_rows_intact(part, ext)
        maps = (("full", full), ("part", part), ("ext", ext), ("est", est))
        r = {name: q_drive.chip_responses(m) for name, m in maps}
        out.append(figures(maps, r, truth, length, old_rows, new_rows, n_old, t_full, t_ext))
    return summarise("synthetic", out, n, n_old, length, "±2 places", int(old_rows.sum()), int(new_rows.sum()),
                     shape_of(full), model)


def old_rows_intact(part, ext):
    """Every layer of ``ext`` starts with ``part``'s rows, bit for bit."""
    assert pipeline.old_rows_unchanged(part, ext)


def shape_of(m):
    return "-".join([str(m.chip.layers[0].w.shape[1])] + [str(l.w.shape[0]) for l in m.chip.layers])


def brisbane(data_dir, seeds, split, model="stdp"):
    sys.path.insert(0, str(ROOT / "tools"))
    from bench_brisbane import load_brisbane

    data = load_brisbane(data_dir)
    n = len(data.reference)
    n_old = int(round(n * split))
    length = 10
    truth = metrics.tolerance_truth(data.gt, 3, "strict")
    old_rows, new_rows = split_rows(data.gt, n_old)
    out = []
    for seed in range(seeds):
        cfg = TrainConfig(features=63, seed=seed)
        t0 = time.perf_counter()
        full = pipeline.make_map(data.reference, cfg, input_scale=1.0 / 255.0, sequence_length=length, model=model)
        t_full = time.perf_counter() - t0
        part = pipeline.make_map(data.reference[:n_old], cfg, input_scale=1.0 / 255.0, sequence_length=length,
                                 model=model)
        old = data.reference[:n_old]
        t0 = time.perf_counter()
        ext = pipeline.extend_map(part, data.reference[n_old:], places=[Place(0) for _ in range(n - n_old)],
                                  earlier=lambda new, old=old: {k: pipeline.responses(new, old, k) for k in ("chip", "float")})
        t_ext = time.perf_counter() - t0
        est = pipeline.extend_map(part, data.reference[n_old:], places=[Place(0) for _ in range(n - n_old)])
        old_rows_intact(part, ext)
        maps = (("full", full), ("part", part), ("ext", ext), ("est", est))
        r = {name: pipeline.responses(m, data.query, "chip") for name, m in maps}
        out.append(figures(maps, r, truth, length, old_rows, new_rows, n_old, t_full, t_ext))
    return summarise("Brisbane sunset2 -> sunset1", out, n, n_old, length, "±3 places (strict)",
                     int(old_rows.sum()), int(new_rows.sum()), shape_of(full), model)


def figures(maps, r, truth, length, old_rows, new_rows, n_old, t_full, t_ext):
    m = dict(maps)
    return {
        "old_part": recall1(m["part"], r["part"], truth[:, :n_old], length, old_rows),
        "old_ext": recall1(m["ext"], r["ext"], truth, length, old_rows),
        "old_est": recall1(m["est"], r["est"], truth, length, old_rows),
        "old_full": recall1(m["full"], r["full"], truth, length, old_rows),
        "new_full": recall1(m["full"], r["full"], truth, length, new_rows),
        "new_ext": recall1(m["ext"], r["ext"], truth, length, new_rows),
        "new_est": recall1(m["est"], r["est"], truth, length, new_rows),
        "full_s": t_full, "extend_s": t_ext,
        # the network training alone: STDP + delta rule vs the new place neurons' delta rule
        "full_train_s": float(m["full"].training["train_seconds"]),
        "extend_train_s": float(m["ext"].training["extended"][-1]["train_seconds"]),
    }


def summarise(name, runs, n, n_old, length, tol, q_old, q_new, shape, model="stdp"):
    keys = runs[0].keys()
    mean = {k: float(np.mean([r[k] for r in runs])) for k in keys}
    return {"route": name, "model": model, "shape": shape, "places": n, "old_places": n_old, "new_places": n - n_old,
            "queries_old": q_old, "queries_new": q_new, "sequence_length": length, "tolerance": tol,
            "seeds": len(runs), "mean": mean, "runs": runs,
            "old_change": mean["old_ext"] - mean["old_part"], "new_vs_full": mean["new_ext"] - mean["new_full"],
            "old_change_est": mean["old_est"] - mean["old_part"], "new_vs_full_est": mean["new_est"] - mean["new_full"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--split", type=float, default=0.5)
    ap.add_argument("--seconds", type=float, default=180.0, help="synthetic route length")
    ap.add_argument("--model", choices=("stdp", "template", "both"), default="both", help="map kind(s) to run")
    ap.add_argument("--skip-brisbane", action="store_true")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    kinds = ("stdp", "template") if a.model == "both" else (a.model,)
    seeds = {k: (1 if k == "template" else a.seeds) for k in kinds}  # templates are deterministic
    results = [synthetic(seeds[k], a.split, a.seconds, k) for k in kinds]
    if a.skip_brisbane:
        pass
    elif (a.data / "brisbane-event-vpr").is_dir():
        results += [brisbane(a.data, seeds[k], a.split, k) for k in kinds]
    else:
        print(f"(Brisbane skipped: {a.data / 'brisbane-event-vpr'} not found)")
    print("| route | kind | map | L | recalibration | old places: part -> extended (change) | old places: full retrain "
          "| new places: full retrain vs extended (diff) | full retrain s (training) | extend s (training) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        m = r["mean"]
        head = f"| {r['route']} ({r['old_places']} + {r['new_places']} places, {r['seeds']} seeds) | {r['model']} | {r['shape']} | {r['sequence_length']} "
        print(f"{head}| on both drives | {m['old_part']:.3f} -> {m['old_ext']:.3f} ({r['old_change']:+.3f}) | "
              f"{m['old_full']:.3f} | {m['new_full']:.3f} vs {m['new_ext']:.3f} ({r['new_vs_full']:+.3f}) | {m['full_s']:.2f} ({m['full_train_s']:.2f}) | "
              f"{m['extend_s']:.2f} ({m['extend_train_s']:.3f}) |")
        print(f"{head}| new drive only (estimated) | {m['old_part']:.3f} -> {m['old_est']:.3f} ({r['old_change_est']:+.3f}) | | "
              f"{m['new_full']:.3f} vs {m['new_est']:.3f} ({r['new_vs_full_est']:+.3f}) | | |")
    if a.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
