#!/usr/bin/env python3
"""Brisbane as an atlas of segments against the single map (and relocalisation).

    nice -n 10 python tools/bench_atlas.py [--data DIR] [--segment-places 200] [--json]
                                           [--starts 20] [--reloc-seconds 30]

Template maps (the default kind, chip numerics on the frames, their own flexible matcher),
sunset2 -> sunset1, strict +-3 places. The single map holds all 641 places; the atlas cuts
the same traverse into segments of ``--segment-places`` (as if a chip held that many),
overlapping by 2 L + 2 places, each segment trained and calibrated on its own stretch.
The atlas is run the daemon's way, bin by bin: the segment in use is chosen by
:class:`lensd.maps.atlas.SeamPilot` from the pose track's atlas-wide position (the bin's
own estimate while the track is not tracking); at a swap the new segment's matcher is
*warmed* with the last L bins run on the host (the software Speck's responses to the same
bins: the daemon keeps the last bins' events for this), or left *cold* (``cold`` rows: it
warms up on the chip, L bins without an estimate). Reported: Recall@1 over every query
after the first L - 1, near seams (queries whose true place lies within L places of a
seam) and away from them, bins without a map (always 0: a swap is between two bins), and
the swaps. Relocalisation: ``--starts`` random start bins; from each, the last bins are
scored against every segment (:func:`lensd.maps.atlas.relocalise`), the best segment is
loaded, and the run goes on; reported: the fraction whose first place estimate after
relocalising is correct, the bins (= seconds) to that first correct place, the host CPU
seconds relocalisation took. Data: ``../shared/data`` (never copied).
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
sys.path.insert(0, str(ROOT / "tools"))

from bench_brisbane import DEFAULT_DATA, load_brisbane  # noqa: E402

LENGTHS = (1, 10, 30)
TOL = 3


def segment_maps(reference, segment_places: int, L: int):
    from lensd.maps import atlas as core_atlas
    from lensd.maps import pipeline

    overlap = core_atlas.default_overlap(L)

    def make(c, places):
        return pipeline.make_map(c, places=places, model="template", sequence_length=L)

    return core_atlas.build_atlas(reference, make, segment_places=segment_places, overlap=overlap)


def responses(at, query):
    from lensd.maps import pipeline

    out = []
    for s in at.segments:
        resp = pipeline.responses(s.map, query, "chip")
        out.append((pipeline.scores(s.map, resp, "chip"), resp.sum(axis=1)))
    return out


def run_atlas(at, per_seg, L: int, *, warm: bool = True, start: int = 0, first_segment: int = 0, use_track=True,
              jump: tuple[int, int, int] | None = None):
    """The daemon's loop over the query bins from ``start``: (atlas place or -1 per bin, swaps).
    ``jump`` (bin, segment, atlas place): a confirming relocalisation's outcome at that bin;
    as in the daemon, the robot moves there unless the segment in use holds the place."""
    from lensd.core import matching, track
    from lensd.io.atlas import route_places
    from lensd.maps.atlas import SeamPilot

    pilot = SeamPilot(at)
    n_q = len(per_seg[0][0])
    cur = first_segment
    m = matching.matcher_for_map(at.segments[cur].map, kind="flexible", length=L)
    tracker = None
    if use_track:
        route = track.Route.from_places([p.position for p in route_places(at)])
        tracker = track.Tracker(route, track.TrackSettings(), kalman_factory=track.filterpy_factory())
    est = np.full(n_q, -1)
    swaps = 0
    for q in range(start, n_q):
        if jump is not None and q == jump[0] and jump[1] != cur:
            s0 = at.segments[cur]
            if not (s0.first <= jump[2] < s0.stop):
                cur, swaps = jump[1], swaps + 1
                m = matching.matcher_for_map(at.segments[cur].map, kind="flexible", length=L)
                single, act = per_seg[cur]
                for b in range(max(start, q - L), q):
                    m.push(single[b], activity=float(act[b]))
                if tracker is not None:
                    tracker = track.Tracker(route, track.TrackSettings(), kalman_factory=track.filterpy_factory())
        single, act = per_seg[cur]
        r = m.push(single[q], activity=float(act[q]))
        first = at.segments[cur].first
        place = None if r.warming_up and q - start + 1 < L else r.place + first
        if place is not None:
            est[q] = place
        pos = None
        if tracker is not None:
            pose = tracker.update(float(q + 1), place, score=r.score, margin=r.margin, spikes=int(act[q]), bins=r.bins,
                                  top_k=[(i + first, s) for i, s in r.top_k])
            if pose.status == "tracking" and pose.place is not None:
                pos = float(pose.place)
        if pos is None and place is not None:
            pos = float(place)
        if pos is None:
            continue
        target = pilot.target(cur, pos)
        if target != cur:
            target = cur + (1 if target > cur else -1)  # one seam at a time
            cur = target
            swaps += 1
            m = matching.matcher_for_map(at.segments[cur].map, kind="flexible", length=L)
            if warm:  # the last L bins, run on the host through the new segment
                single, act = per_seg[cur]
                for b in range(max(start, q - L + 1), q + 1):
                    m.push(single[b], activity=float(act[b]))
    return est, swaps


def recall(est, gt_wide, rows):
    rows = [q for q in rows if gt_wide[q].any()]
    ok = [est[q] >= 0 and gt_wide[q, est[q]] for q in rows]
    return float(np.mean(ok)) if ok else float("nan"), len(rows)


def relocalise_runs(at, per_seg, query, L: int, starts: int, seed: int, gt_wide, bins: int, confirm: bool = True):
    """Relocalisation from random start bins, the daemon's way: score the last ``bins`` bins
    against every segment on the host, load the best, run on; ``bins`` bins later a second
    search over all ``2 * bins`` kept bins confirms it or moves the robot (``confirm``).
    First correct place, CPU of both searches."""
    from lensd.maps.atlas import relocalise

    rng = np.random.default_rng(seed)
    n_q = len(query)
    out = []
    for s in rng.integers(bins, n_q - 60, starts):
        c0 = time.process_time()
        best = relocalise([x[0][s - bins:s] for x in per_seg], [x[1][s - bins:s] for x in per_seg],
                          [seg.map for seg in at.segments], L)
        jump = None
        if confirm and s + bins < n_q:
            conf = relocalise([x[0][s - bins:s + bins] for x in per_seg], [x[1][s - bins:s + bins] for x in per_seg],
                              [seg.map for seg in at.segments], 2 * bins)
            if conf.segment is not None:
                jump = (int(s + bins), conf.segment, at.segments[conf.segment].first + conf.place)
        cpu = time.process_time() - c0
        est, _ = run_atlas(at, per_seg, L, start=int(s - bins), first_segment=best.segment, jump=jump)
        later = [q for q in range(s, n_q) if est[q] >= 0]
        first_ok = next((q for q in later if gt_wide[q, est[q]]), None)
        out.append({"start": int(s), "segment": best.segment, "first_correct_after_bins":
                    None if first_ok is None else int(first_ok - s + 1),
                    "first_estimate_correct": bool(later and gt_wide[later[0], est[later[0]]]),
                    "cpu_s": round(cpu, 4)})
    ok = [r["first_correct_after_bins"] for r in out if r["first_correct_after_bins"] is not None]
    return {"starts": len(out), "relocalised": len(ok) / max(len(out), 1),
            "first_estimate_correct": float(np.mean([r["first_estimate_correct"] for r in out])),
            "bins_to_first_correct_median": float(np.median(ok)) if ok else None,
            "bins_to_first_correct_worst": int(max(ok)) if ok else None,
            "cpu_s_median": float(np.median([r["cpu_s"] for r in out])),
            "cpu_s_worst": float(max(r["cpu_s"] for r in out)), "runs": out}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--segment-places", type=int, default=200)
    p.add_argument("--starts", type=int, default=20)
    p.add_argument("--reloc-bins", type=int, default=None, help="bins of history relocalisation scores (default L)")
    p.add_argument("--lengths", default=",".join(map(str, LENGTHS)), help="sequence lengths, e.g. 1,10,30")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if not (a.data / "brisbane-event-vpr").is_dir():
        print(f"Brisbane data not found under {a.data}", file=sys.stderr)
        return 69
    from lensd.core.metrics import tolerance_truth
    from lensd.io.atlas import Atlas, Segment
    from lensd.maps import pipeline

    data = load_brisbane(a.data)
    gt = tolerance_truth(data.gt, TOL, "strict")
    result: dict = {"segment_places": a.segment_places, "lengths": {}}
    for L in (int(x) for x in a.lengths.split(",")):
        t0 = time.perf_counter()
        single_map = pipeline.make_map(data.reference, model="template", sequence_length=L)
        single = Atlas([Segment(0, single_map, b"")], 0)
        at = segment_maps(data.reference, a.segment_places, L)
        per_single, per_seg = responses(single, data.query), responses(at, data.query)
        rows = list(range(L - 1, len(data.query)))
        seams = at.seams()
        true_place = [np.nonzero(data.gt[q])[0] for q in range(len(data.query))]
        near = [q for q in rows if len(true_place[q]) and min(abs(float(np.mean(true_place[q])) - s) for s in seams) <= L]
        far = [q for q in rows if q not in set(near)]
        e_single, _ = run_atlas(single, per_single, L)
        e_warm, sw = run_atlas(at, per_seg, L, warm=True)
        e_cold, _ = run_atlas(at, per_seg, L, warm=False)
        e_raw = run_atlas(single, per_single, L, use_track=False)[0]
        res = {
            "segments": len(at.segments), "overlap": at.overlap, "swaps": sw, "bins_without_map": 0,
            "single_map": recall(e_single, gt, rows)[0],
            "single_map_no_track": recall(e_raw, gt, rows)[0],
            "atlas_warm": recall(e_warm, gt, rows)[0], "atlas_cold": recall(e_cold, gt, rows)[0],
            "atlas_warm_near_seams": recall(e_warm, gt, near)[0], "atlas_warm_away": recall(e_warm, gt, far)[0],
            "single_near_seams": recall(e_single, gt, near)[0], "near_seam_bins": len(near),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        result["lengths"][L] = res
        print(f"L={L:2d}: {res['segments']} segments (overlap {res['overlap']}), {sw} swaps; Recall@1 single map "
              f"{res['single_map']:.3f} (no track {res['single_map_no_track']:.3f}), atlas {res['atlas_warm']:.3f} "
              f"(cold swaps {res['atlas_cold']:.3f}); near seams {res['atlas_warm_near_seams']:.3f} "
              f"({len(near)} bins; single map there {res['single_near_seams']:.3f}), away {res['atlas_warm_away']:.3f}; "
              f"bins without a map 0", flush=True)
        if L == 10:
            res["relocalisation"] = relocalise_runs(at, per_seg, data.query, L, a.starts, 0, gt,
                                                    a.reloc_bins or L)
        if "relocalisation" in res:
            r = res["relocalisation"]
            print(f"      relocalisation, {r['starts']} random starts: relocalised {r['relocalised']:.2f}, first estimate "
                  f"correct {r['first_estimate_correct']:.2f}, bins to the first correct place median "
                  f"{r['bins_to_first_correct_median']} worst {r['bins_to_first_correct_worst']}, host CPU "
                  f"median {r['cpu_s_median']:.3f} s worst {r['cpu_s_worst']:.3f} s", flush=True)
    if a.json:
        print(json.dumps(result, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
