#!/usr/bin/env python3
"""Benchmark maps that learn from every repeat: experiences under a condition change.

    python tools/bench_experiences.py [--seeds 0 1 2] [--seconds 60] [--model template|stdp|both]
                                      [--contrast-b 0.3] [--json]

The synthetic street (``lensd.io.synth``) under two conditions: A, the default scene
contrast (``scene_contrast`` 0.6), and B, the same street, camera and motion at a lower scene
contrast (``--contrast-b``, default 0.3: every log-intensity difference halved, as at dusk;
about half the events). Per seed and map kind:

* teach under A: a map of the A reference drive (time places, 1 s, with positions);
* **with**: that map extended (``lensd.teach.build.extend``, experiences ``auto``) with a
  repeat under B (the B reference drive: the same path as the teach, rendered under B);
  its bins revisit mapped places by position, so they become experiences of those places
  (place ids unchanged; the map's place count stays);
* **doubled**: the same repeat added with ``experiences="off"`` (every bin a new place, what
  ``map extend`` did before: the map doubles);
* **without**: the A map alone.

Evaluated on a further repeat under B (the B query drive: another pace, stops, lateral and
heading offsets) and, as a check, on the A query drive: Recall@1 at L = 1, 4 and 10, the
map's own online matcher (its kind's: diagonal for stdp, flexible for template), chip
numerics on the software Speck's event path, ground truth from positions (within 3 x the
map's place spacing, the default of ``lensd eval --events``). Also each map's neurons and
whether it fits on Speck2f (``pipeline.place_fit``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lensd.core import experiences, matching  # noqa: E402
from lensd.io import synth  # noqa: E402
from lensd.io.mapfile import Preprocessing  # noqa: E402
from lensd.maps import pipeline  # noqa: E402
from lensd.teach import build as teach  # noqa: E402
from lensd.teach import route  # noqa: E402

LS = (1, 4, 10)


def track_of(trav) -> route.Track:
    return route.parse_positions(synth.positions_csv(trav))


def recall(m, drive, qpos, length) -> float:
    resp = drive.chip_responses(m)
    single = pipeline.scores(m, resp, "chip")
    mt = matching.matcher_for_map(m, length=length)
    seq = pipeline.sequence_scores(single, length, mt, resp.sum(axis=1))
    truth, _ = teach.truth_from_positions(m, qpos)
    best = seq.argmax(axis=1)
    rows = np.arange(len(best)) >= length - 1
    rows &= truth.any(axis=1)
    return float(truth[np.arange(len(best)), best][rows].mean())


def run(seed: int, seconds: float, model: str, contrast_b: float) -> dict:
    a = synth.generate_route(synth.RouteConfig(seed=seed, duration_s=seconds))
    b = synth.generate_route(synth.RouteConfig(seed=seed, duration_s=seconds, scene_contrast=contrast_b))
    pre = Preprocessing()
    t0 = time.perf_counter()
    base, _ = teach.build_map(a.reference.events, pre=pre, track=track_of(a.reference), every_s=1.0,
                              sequence_length=4, model=model)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    with_exp, rep = teach.extend(base, b.reference.events, track=track_of(b.reference), every_s=1.0,
                                 earlier=[a.reference.events])
    t_ext = time.perf_counter() - t0
    doubled, _ = teach.extend(base, b.reference.events, track=track_of(b.reference), every_s=1.0,
                              earlier=[a.reference.events], experiences="off")
    out = {"seed": seed, "model": model, "places": experiences.n_places(base), "build_s": t_build, "extend_s": t_ext,
           "experiences": rep["experiences"], "new_places": rep["new_places"], "by": rep["experiences_by"]}
    for cond, pair in (("B", b), ("A", a)):
        q = teach.read_drive(pair.query.events, pre)
        centres = q.t0 + q.bin_us * (np.arange(q.n_bins) + 0.5)
        qpos = track_of(pair.query).at(centres)
        for name, m in (("without", base), ("with", with_exp), ("doubled", doubled)):
            for L in LS:
                out[f"{cond}_{name}_L{L}"] = recall(m, q, qpos, L)
    for name, m in (("without", base), ("with", with_exp), ("doubled", doubled)):
        out[f"{name}_neurons"] = int(m.shape[2])
        out[f"{name}_map_places"] = experiences.n_places(m)
        out[f"{name}_fits"] = bool(pipeline.place_fit(m, m.shape[2]).fits)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--model", choices=("template", "stdp", "both"), default="both")
    ap.add_argument("--contrast-b", type=float, default=0.3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    kinds = ("template", "stdp") if a.model == "both" else (a.model,)
    runs = [run(s, a.seconds, k, a.contrast_b) for k in kinds for s in a.seeds]
    if a.json:
        print(json.dumps(runs))
        return 0
    print(f"synthetic {a.seconds:g} s routes, seeds {' '.join(map(str, a.seeds))}; A: scene contrast 0.6, "
          f"B: {a.contrast_b:g}; teach A, repeat B added; Recall@1 on a further repeat (mean over seeds)")
    print("| kind | query | map | neurons (places) | fits | L=1 | L=4 | L=10 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for k in kinds:
        rs = [r for r in runs if r["model"] == k]
        for cond in ("B", "A"):
            for name in ("without", "with", "doubled"):
                vals = [np.mean([r[f"{cond}_{name}_L{L}"] for r in rs]) for L in LS]
                neu = np.mean([r[f"{name}_neurons"] for r in rs])
                pl = np.mean([r[f"{name}_map_places"] for r in rs])
                fits = all(r[f"{name}_fits"] for r in rs)
                print(f"| {k} | {cond} | {name} | {neu:.0f} ({pl:.0f}) | {'yes' if fits else 'NO'} | "
                      + " | ".join(f"{v:.3f}" for v in vals) + " |")
        ex = np.mean([r["experiences"] for r in rs])
        npl = np.mean([r["new_places"] for r in rs])
        print(f"({k}: the repeat added {ex:.1f} experiences and {npl:.1f} new places on average, by "
              f"{rs[0]['by']}; extend {np.mean([r['extend_s'] for r in rs]):.1f} s, build {np.mean([r['build_s'] for r in rs]):.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
