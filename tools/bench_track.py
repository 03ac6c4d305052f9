#!/usr/bin/env python3
"""How much the pose track helps: Recall@1 and along-route error with and without it.

    python tools/bench_track.py [--data DIR] [--seconds 180] [--seed 0] [--json]

Two routes, each at L = 1, 4, 10, 30 (online matcher, chip numerics, tolerance ±3 places),
exactly what ``lensd eval --track`` computes (lensd.maps.pipeline.evaluate_track):

- Brisbane Event VPR sunset2 -> sunset1 (needs ``../shared/data``, or ``--data``): the
  49-63-641 map of tools/bench_brisbane.py (seed 0). The map has no positions: places only.
- the synthetic route (``lensd demo-data --seconds 180 --seed 0``, written to a temporary
  directory and read back as ``lensd eval`` reads it). Its map has positions: metres too.

The noise model was fitted on synthetic seeds 1 and 2 (tools/fit_track_noise.py); neither
route here was used for it. Prints a markdown table (the README's), and with ``--json``
every figure as one JSON object on the last line.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

LENGTHS = (1, 4, 10, 30)
DATA_CANDIDATES = (ROOT.parent / "shared" / "data", ROOT.parents[1] / "shared" / "data")


def brisbane(data: Path, model: str = "stdp"):
    from lensd.core.network import TrainConfig
    from lensd.io import dataset
    from lensd.maps import pipeline

    d = data / "brisbane-event-vpr"
    r = dataset.load_frames(d / "sunset2", d / "sunset2.csv")
    q = dataset.load_frames(d / "sunset1", d / "sunset1.csv")
    gt = dataset.load_ground_truth(d / "ground_truth_sunset2_sunset1.npy", len(q), len(r))
    m = pipeline.make_map(r.reshape(len(r), -1), TrainConfig(features=63, seed=0), input_scale=1.0 / 255.0,
                          model=model)
    return m, q.reshape(len(q), -1), gt


def synthetic(seconds: float, seed: int, tmp: Path):
    from lensd.core.frontend import FrontEnd
    from lensd.io import mapfile, synth
    from lensd.maps import demo

    pair = synth.generate_route(demo.route_config(seconds, seed))
    synth.write_route(pair, tmp)
    m = demo.train_route_map(pair)
    mapfile.save(m, tmp / "demo.lensmap")
    m = mapfile.load(tmp / "demo.lensmap")
    # the query's event counts per input pixel and bin, on the scale the map was made from
    # and the daemon feeds it (the PNG frames demo-data writes are counts x 8, saturated)
    q = synth.input_frames(pair.query, pair.config, FrontEnd.from_preprocessing(m.preprocessing))
    return m, q.reshape(len(q), -1).astype(np.float64), np.load(tmp / "ground_truth.npy")


def figures(m, q_counts, gt) -> dict[int, dict]:
    """At each L, the map's own online matcher (diagonal for STDP maps, paced for
    template maps, as the daemon and ``lensd eval`` choose) feeding the track."""
    from lensd.core import matching
    from lensd.maps import pipeline

    resp = pipeline.responses(m, q_counts, "chip")
    single = pipeline.scores(m, resp, "chip")
    act = resp.sum(axis=1)
    return {L: pipeline.evaluate_track(m, single, act, gt, L, matcher=matching.matcher_for_map(m, length=L), activity=act)
            for L in LENGTHS}


def table(name: str, res: dict[int, dict]) -> list[str]:
    rows = []
    for L, r in res.items():
        raw, t = r["raw"], r["track"]
        tk = t["tracked"]
        metres = ""
        if "error_m" in t:
            metres = f" | {raw['error_m']['p95']:.0f} → {t['error_m']['p95']:.0f}"
        else:
            metres = " | –"
        rows.append(
            f"| {name} | {L} | {raw['recall_at_1']:.3f} → **{t['recall_at_1']:.3f}** | "
            f"{raw['error_places']['mean']:.1f} → {t['error_places']['mean']:.1f} | "
            f"{raw['error_places']['p95']:.0f} → {t['error_places']['p95']:.0f}{metres} | {t['lost_fraction']:.2f} | "
            f"{tk['raw_recall_at_1']:.3f} → {tk['recall_at_1']:.3f} | "
            f"{tk['raw_error_places']['p95']:.0f} → {tk['error_places']['p95']:.0f} | {tk['within_2_sigma']:.2f} |")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--seconds", type=float, default=180.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--template", action="store_true", help="also Brisbane with a template map (its own matcher)")
    a = ap.parse_args(argv)
    out: dict[str, dict] = {}
    data = a.data or next((d for d in DATA_CANDIDATES if (d / "brisbane-event-vpr").is_dir()), None)
    if data is not None and (data / "brisbane-event-vpr").is_dir():
        out["Brisbane, stdp map, diagonal matcher"] = figures(*brisbane(data))
        if a.template:
            tm = brisbane(data, "template")
            out[f"Brisbane, template map, {tm[0].matching.get('kind', 'diagonal')} matcher"] = figures(*tm)
    else:
        print("(Brisbane skipped: no brisbane-event-vpr under ../shared/data; give --data)", file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        m, q, gt = synthetic(a.seconds, a.seed, Path(tmp))  # the demo map: the default kind, its own matcher
        mt = m.matching.get("kind", "diagonal")
        out[f"synthetic seed {a.seed} (the demo route), {m.kind} map, {mt} matcher"] = figures(m, q, gt)
    print("| route | L | Recall@1 raw → track | mean error, places | p95 error, places | p95 error, m | lost | "
          "while tracking: R@1 raw → track | p95 raw → track | within 2σ |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, res in out.items():
        print("\n".join(table(name, res)))
    if a.json:
        print(json.dumps({k: {str(L): r for L, r in v.items()} for k, v in out.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
