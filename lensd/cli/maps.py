"""``lensd train``, ``lensd map info|check|import`` and ``lensd demo-data``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lensd.cli import teach
from lensd.cli.common import (
    Progress,
    add_truth_arguments,
    atlas_path,
    command,
    feature_count,
    int_at_least,
    number_at_least,
    out_dir,
    out_file,
    save_output,
)
from lensd.cli.evaluate import _input_counts
from lensd.cli.text import printable
from lensd.core.matching import DEFAULT_SEQUENCE_LENGTH
from lensd.errors import EX_USAGE, OutputError, UsageError

# --- train ------------------------------------------------------------------------------

def cmd_train(a) -> int:
    from lensd.core.network import TrainConfig
    from lensd.io import dataset, mapfile
    from lensd.maps import pipeline

    if a.events:  # teach and repeat: a map from an event recording (lensd/teach_cli.py)
        if a.loop:
            raise UsageError("--loop is for maps from frames so far (with --events it would be ignored)")
        return teach.cmd_train_events(a)
    if not a.reference:
        raise UsageError("train needs --reference DIR (frames) or --events FILE (a recording)")
    if a.model != "stdp" and a.features != "auto":
        print(f"note: --features sets the STDP network's feature layer; the {a.model} map ignores it "
              "(--model stdp for the paper's network)", file=sys.stderr)
    progress = Progress(False if a.quiet else None)
    progress.stage(1, 3, f"loading frames from {a.reference}")
    frames = dataset.load_frames(a.reference, a.csv)
    pre = None
    scale = 1.0 / 255.0  # PNG event frames are 8-bit
    if frames.shape[1:] != (a.input_size, a.input_size) and frames.shape[1] > a.input_size:
        stride = min(frames.shape[1], frames.shape[2]) // a.input_size
        side = stride * a.input_size  # the ROI: the top-left square the selection covers
        pre = mapfile.Preprocessing(
            sensor_size=(frames.shape[2], frames.shape[1]),
            roi_origin=(0, 0),
            roi_cut=(side - 1, side - 1),
            stride=stride,
            pixel=(stride // 2 - 1, stride // 2 - 1),
        )
        frames = dataset.select_pixels(frames, stride)[:, : a.input_size, : a.input_size]
    counts = frames.reshape(len(frames), -1)
    if a.features == "auto":
        from lensd.core.chip import max_features

        features = max_features(counts.shape[1], len(counts), pre)
    else:
        features = int(a.features)
    cfg = TrainConfig(features=features, seed=a.seed, epochs_feat=a.epochs_feat, epochs_out=a.epochs_out)
    progress.done()
    source = f"lensd train {Path(a.reference).name}"
    if a.segment_places:  # an atlas on request
        return _train_atlas(a, counts, cfg, pre, scale, source, a.segment_places)
    m = pipeline.make_map(
        counts, cfg, preprocessing=pre, input_scale=scale, sequence_length=a.sequence_length,
        source=source, progress=progress,
        model=a.model,
    )
    if a.loop:  # a closed route: the pose track wraps from the last place to the first
        m.matching["loop"] = True
    fit = _fit(m)
    if not fit.fits:  # the route does not fit one chip: an atlas of segments that do
        most = pipeline.max_places(0, 0, fits=lambda p: pipeline.place_fit(m, p).fits)
        if most > default_overlap(a.sequence_length):
            print(f"{m.shape[2]} places do not fit on one Speck2f (at most {most} for this map kind): "
                  "writing an atlas of segments", file=sys.stderr)
            return _train_atlas(a, counts, cfg, pre, scale, source, most)
    save_output("the map", a.out, lambda: mapfile.save(m, a.out))
    if not a.quiet:
        print(f"trained {m.shape[0]}-{m.shape[1]}-{m.shape[2]} in {m.training['train_seconds']:.2f} s; "
              f"map {m.map_id} -> {a.out}; {'fits' if fit.fits else 'does NOT fit'} on Speck2f")
        if not fit.fits:
            print(fit.describe())
    return 0


def _train_atlas(a, counts, cfg, pre, scale, source: str, segment_places: int) -> int:
    """``lensd train`` of a route as an atlas of segments of at most ``segment_places``."""
    from dataclasses import replace as dc_replace

    from lensd.io import atlas as atlasfile
    from lensd.maps import atlas as core_atlas
    from lensd.maps import pipeline

    overlap = a.overlap or default_overlap(a.sequence_length)
    if segment_places <= overlap:
        raise UsageError(f"--segment-places {segment_places} must be more than the overlap {overlap} "
                         "(two sequence windows and a margin; --overlap)")
    progress = Progress(False if a.quiet else None)

    def make(c, places):
        seg_cfg = cfg
        if a.features == "auto" and a.model == "stdp":
            from lensd.core.chip import max_features

            seg_cfg = dc_replace(cfg, features=max_features(c.shape[1], len(c), pre))
        m = pipeline.make_map(c, seg_cfg, preprocessing=pre, places=places, input_scale=scale,
                              sequence_length=a.sequence_length, source=source, model=a.model)
        fit = _fit(m)
        if not fit.fits:
            raise UsageError(f"a segment of {len(c)} places does not fit on Speck2f: " + "; ".join(fit.problems)
                             + " (a smaller --segment-places)")
        return m

    at = core_atlas.build_atlas(counts, make, segment_places=segment_places, overlap=overlap, source=source,
                                progress=lambda i, n: progress(i, n, "segments"))
    progress.done()
    out = atlas_path(a.out)
    save_output("the atlas", out, lambda: atlasfile.save(at, out))
    if not a.quiet:
        print(f"atlas {at.atlas_id}: {at.places} places in {len(at.segments)} segments of at most {segment_places} "
              f"(overlap {overlap}) -> {out}")
    return 0


def default_overlap(sequence_length: int) -> int:
    from lensd.maps.atlas import default_overlap as d

    return d(sequence_length)


def _fit(m):
    from lensd.core.chip import check_chip_fit

    return check_chip_fit(m.chip, m.preprocessing)



# --- map ----------------------------------------------------------------------------------

def _is_atlas_file(path: str) -> bool:
    from lensd.io import atlas as atlasfile

    try:
        with open(path, "rb") as f:
            return atlasfile.is_atlas(f.read(8))
    except OSError:
        return False


def most_places_text(inputs: int, stdp_features: int = 63) -> str:
    """The most places one Speck2f holds per map kind for ``inputs`` inputs (the place
    layer split over cores as the fit check allows), with the cores it takes."""
    from lensd.core.chip import LayerSpec, most_places

    side = int(round(inputs ** 0.5))
    kx, ky = (side, side) if side * side == inputs else (inputs, 1)
    kinds = {
        "template": ([LayerSpec("knee", 1, kx, ky, 4 * inputs), LayerSpec("compress", 4 * inputs, 1, 1, inputs)], inputs),
        f"stdp ({stdp_features} features)": ([LayerSpec("feature", 1, kx, ky, stdp_features)], stdp_features),
    }
    lines = [f"most places on one Speck2f for {inputs} inputs:"]
    for name, (pre, c) in kinds.items():
        got = most_places(pre, c)
        lines.append(f"  {name:22s} {got[0]:6d} places on {got[1]} place core(s)"
                     + (f" + {max(got[1] - 2, 0)} relay(s)" if got[1] > 2 else "")
                     + f", after {len(pre)} core(s) of features")
    return "\n".join(lines)


def cmd_map(a) -> int:
    from lensd.io import atlas as atlasfile
    from lensd.io import mapfile

    if a.map_cmd == "info":
        if _is_atlas_file(a.map):
            at = atlasfile.load(a.map)
            body = dict(at.summary(), source=at.source, created=at.created,
                        segments=[dict(mapfile.summary(s.map), segment=k, first=s.first)
                                  for k, s in enumerate(at.segments)])
            print(json.dumps(body, indent=2, default=str))
            return 0
        m = mapfile.load(a.map)
        print(json.dumps(mapfile.summary(m), indent=2, default=str))  # ASCII JSON: control characters escaped
        return 0
    if a.map_cmd == "check":
        if a.map is None:
            if not a.inputs:
                raise UsageError("map check needs MAP or --inputs N (the most places per map kind)")
            print(most_places_text(a.inputs, a.features_stdp))
            return 0
        if _is_atlas_file(a.map):
            at = atlasfile.load(a.map)
            print(printable(f"atlas {at.atlas_id}: {at.places} places, {len(at.segments)} segments, overlap {at.overlap}"))
            ok = True
            for k, sg in enumerate(at.segments):
                rep = _fit(sg.map)
                ok &= rep.fits
                print(printable(f"segment {k} (atlas places {sg.first}..{sg.stop - 1}), map {sg.map_id}: "
                                + ("fits" if rep.fits else "does NOT fit: " + "; ".join(rep.problems))))
            return 0 if ok else 1
        m = mapfile.load(a.map)
        rep = _fit(m)
        print(printable(f"map {m.map_id}: {m.shape[0]}-{m.shape[1]}-{m.shape[2]}"))
        print(printable(rep.describe(), keep_newlines=True))
        from lensd.maps import pipeline

        most = pipeline.max_places(0, 0, fits=lambda p: pipeline.place_fit(m, p).fits)
        print(printable(f"most places on one Speck2f with this map's layers: {most}"
                        + (f" (inputs {m.shape[0]}); longer routes: an atlas (lensd train --segment-places)")))
        return 0 if rep.fits else 1
    if a.map_cmd == "import":
        from lensd.io.pth import import_lens_pth

        out = a.out or str(Path(a.map).with_suffix(".lensmap").name)
        out_file(out)
        m = import_lens_pth(a.map, sequence_length=a.sequence_length)
        if a.reference:  # calibrate on the mapping traverse, as lensd's own maps are
            from lensd.maps import pipeline

            pipeline.calibrate(m, _input_counts(m, a.reference, a.csv))
        save_output("the map", out, lambda: mapfile.save(m, out))
        rep = _fit(m)
        print(printable(f"imported {a.map} -> {out}: map {m.map_id}, {m.shape[0]}-{m.shape[1]}-{m.shape[2]}, "
                        f"{'fits' if rep.fits else 'does NOT fit'} on Speck2f"))
        return 0
    a._parser.print_help()
    return EX_USAGE



# --- demo-data ----------------------------------------------------------------------------

def cmd_demo_data(a) -> int:
    from lensd.io import mapfile, synth
    from lensd.maps import demo

    out = Path(a.outdir)
    progress = Progress()
    pair = synth.generate_route(demo.route_config(a.seconds, a.seed), progress=progress)
    try:
        synth.write_route(pair, out, progress=progress)
    except OSError as e:
        raise OutputError(f"cannot write the demo route to {str(out)!r}: {e.strerror or e}") from None
    m = demo.train_route_map(pair, progress=progress)
    save_output("the map", out / "demo.lensmap", lambda: mapfile.save(m, out / "demo.lensmap"))
    progress.done()
    print(printable(f"wrote the demo route to {out}: {len(pair.reference.events)} + {len(pair.query.events)} events, "
                    f"{pair.ground_truth.shape[1]} reference / {pair.ground_truth.shape[0]} query places, map {m.map_id}"))
    return 0




# --- map choose -----------------------------------------------------------------------------

def cmd_map_choose(a) -> int:
    """``lensd map choose``: every map x online matcher on one labelled repeat; the best to --out."""
    from dataclasses import replace

    from lensd.core.experiences import n_places
    from lensd.io import dataset, mapfile
    from lensd.maps.evaluate import CHOICE_LEVEL, best_pipeline, compare_pipelines, fewest_blocks

    if bool(a.query) == bool(a.events):
        raise UsageError("map choose needs one repeat of the route: --query DIR with --ground-truth GT.npy (frames), "
                         "or --events FILE with --positions CSV or --ground-truth GT.npy")
    if a.query and not a.ground_truth:
        raise UsageError("map choose --query DIR needs --ground-truth GT.npy")
    maps = []
    for path in a.map:
        if _is_atlas_file(path):
            raise UsageError(f"{path}: map choose compares single maps (choose on one segment's stretch of the route)")
        maps.append((path, mapfile.load(path)))
    sizes = {n_places(m) for _, m in maps}
    if len(sizes) > 1:
        raise UsageError("the maps hold different numbers of places (" + ", ".join(f"{p}: {n_places(m)}" for p, m in maps)
                         + "): choose compares maps made from the same drive")
    L = a.sequence_length or maps[0][1].sequence_length
    if a.events:
        teach._positions_beside(a)
    candidates, tol, tol_note = [], a.tolerance, {"tolerance": a.tolerance}
    for path, m in maps:
        if a.events:
            q, gt, tol, tol_note, resp = teach.event_query(a, m, "map choose")
        else:
            q, resp = _input_counts(m, a.query, a.csv), None
            gt = dataset.load_ground_truth(a.ground_truth, len(q), n_places(m))
        if L > len(q):
            raise UsageError(f"sequence length {L} is longer than the repeat's {len(q)} queries: nothing to compare")
        candidates.append((path, m, q, gt, resp))
    rows = compare_pipelines(candidates, tolerance=tol, length=L, numerics=a.numerics, tolerance_mode=a.tolerance_mode)
    b = best_pipeline(rows, L)
    blocks, need = len(rows[0]["correct"]) // L, fewest_blocks()
    win = rows[b]
    m = next(m for path, m in maps if path == win["map"])
    repeat = a.events or a.query
    chosen_note = {"repeat": Path(repeat).name, "queries": len(candidates[0][2]), "sequence_length": L, **tol_note,
                   "tolerance_mode": a.tolerance_mode, "numerics": a.numerics,
                   "pipelines": [{k: (Path(v).name if k == "map" else v) for k, v in r.items() if k != "correct"}
                                 for r in rows],
                   "rule": f"the first map's own matcher, unless others do better than it in more blocks of {L} "
                           f"queries than they do worse (one-sided sign test at {CHOICE_LEVEL}): then the best of "
                           "those by Recall@1",
                   "blocks": blocks,
                   "chosen": {"map": Path(win["map"]).name, "kind": win["kind"], "matcher": win["matcher"]}}
    out = replace(m, matching={**m.matching, "kind": win["matcher"], "sequence_length": int(L)},
                  training={**m.training, "chosen": chosen_note})
    save_output("the map", a.out, lambda: mapfile.save(out, a.out))
    table = sys.stderr if a.json else sys.stdout
    where = (f"tolerance {tol_note['tolerance_m']:g} m (positions)" if "tolerance_m" in tol_note
             else f"tolerance ±{tol} places ({a.tolerance_mode})")
    print(printable(f"repeat {repeat}: {chosen_note['queries']} queries, L={L}, {where}, {a.numerics} numerics"), file=table)
    width = max(len(Path(r["map"]).name) for r in rows)
    print(f"{'map':{width}s}  {'kind':9s}{'matcher':9s}{'R@1':>7s}{'PR-AUC':>8s}{'R@100P':>8s}", file=table)
    for i, r in enumerate(rows):
        print(printable(f"{Path(r['map']).name:{width}s}  {r['kind']:9s}{r['matcher']:9s}{r['recall_at_1']:7.3f}"
                        f"{r['pr_auc']:8.3f}{r['recall_at_100p']:8.3f}" + ("  <- chosen" if i == b else "")), file=table)
    print(printable(f"chosen: {win['kind']} map {Path(win['map']).name} with the {win['matcher']} matcher, L={L} "
                    f"-> {a.out} (map {out.map_id})"), file=table)
    if blocks < need:
        print(f"note: {len(rows[0]['correct'])} scored queries make {blocks} blocks of {L}; leaving the first map's own "
              f"matcher takes at least {need} (another pipeline ahead in every one): this repeat cannot choose "
              "anything else. A longer repeat, or a shorter --sequence-length, can.", file=sys.stderr)
    if a.json:
        print(json.dumps({**chosen_note, "out": str(a.out), "map_id": out.map_id}))
    return 0


def add_arguments(sub) -> argparse._SubParsersAction:
    """``train``, ``map`` (info, check, import) and ``demo-data``; returns the ``map`` subcommands
    for the other modules' ``map`` verbs."""
    t = command(sub, "train", "train a place map from a directory of event frames",
                "Train a LENS place map (one output neuron per frame = place) from a directory of event frames "
                "(8-bit PNG, one per place), quantise it for Speck2f and say whether it fits the chip.")
    t.add_argument("--reference", metavar="DIR", help="directory of the reference traverse's frames (or --events FILE)")
    t.add_argument("--csv", metavar="FILE", help="frame order (Image_name,index); default: name order")
    t.add_argument("--features", default="auto", type=feature_count, metavar="N|auto",
                   help="feature neurons; 'auto' (default): as many as fit on Speck2f, up to 200 (641 places: 64)")
    t.add_argument("--seed", type=int_at_least(0), default=0, help="training seed")
    t.add_argument("--epochs-feat", type=int_at_least(1), default=64, metavar="N", help="feature-layer (STDP) epochs")
    t.add_argument("--epochs-out", type=int_at_least(1), default=128, metavar="N", help="place-layer (delta rule) epochs")
    t.add_argument("--input-size", type=int_at_least(1), default=10, metavar="PIXELS",
                   help="side of the input grid, in pixels, for frames larger than it")
    t.add_argument("--sequence-length", type=int_at_least(1), default=DEFAULT_SEQUENCE_LENGTH, metavar="PLACES",
                   help="matcher sequence length stored in the map, in places (bins)")
    t.add_argument("--model", choices=("stdp", "template"), default="template",  # lensd.core.models.DEFAULT_KIND
                   help="map kind: fixed knee features with one-shot place templates (default), "
                        "or the paper's STDP network")
    t.add_argument("--out", required=True, metavar="MAP", type=out_file,
                   help="the .lensmap to write (its directory must exist)")
    t.add_argument("--quiet", action="store_true", help="print nothing: no progress bar, no summary line")
    t.add_argument("--segment-places", type=int_at_least(2), default=None, metavar="N",
                   help="write an atlas of segment maps of at most N places (FILE.lensatlas), from frames or "
                        "--events (each segment calibrated on its own stretch of the drive); without it, an atlas "
                        "only when the route does not fit one chip (segments as large as fit)")
    t.add_argument("--overlap", type=int_at_least(1), default=None, metavar="PLACES",
                   help="places consecutive atlas segments share (default: 2 x sequence length + 2)")
    t.add_argument("--loop", action="store_true",
                   help="the route is closed (its end joins its start): stored in the map for the pose track")
    teach.add_train_arguments(t)
    t.set_defaults(func=cmd_train)

    mp = command(sub, "map", "inspect, import, check or push place maps",
                 "Place maps (.lensmap files): show their metadata, check that they fit on Speck2f, import an "
                 "original LENS .pth model, send one to a running daemon.")
    ms = mp.add_subparsers(dest="map_cmd", metavar="MAP_COMMAND", title="map commands")
    x = command(ms, "info", "show a map's (or an atlas's, with its segments) metadata as JSON")
    x.add_argument("map", metavar="MAP", help="a .lensmap or .lensatlas file")
    x = command(ms, "check", "check that a map fits on Speck2f (exit 1 if not)",
                "Report per-core memory use of a map's layers and the core each goes to (a place layer too big "
                "for one core split over several), or why it does not fit, and the most places one chip holds "
                "with the map's layers; exit 1 when it does not fit. An atlas: every segment. Without MAP, "
                "--inputs N: the most places one Speck2f holds per map kind for N inputs.")
    x.add_argument("map", metavar="MAP", nargs="?", help="a .lensmap or .lensatlas file")
    x.add_argument("--inputs", type=int_at_least(1), metavar="N",
                   help="without MAP: the network's input size (e.g. 49 for 7x7)")
    x.add_argument("--features-stdp", type=int_at_least(1), default=63, metavar="N",
                   help="the STDP kind's feature layer for --inputs (default 63, the paper's)")
    x = command(ms, "import", "import an original LENS .pth model",
                "Convert an original LENS model (.pth, a torch zip) to a .lensmap without torch: no pickle code runs.")
    x.add_argument("map", metavar="PTH", help="the .pth model file")
    x.add_argument("--out", metavar="MAP", help="the .lensmap to write; default: the .pth's name with .lensmap, here")
    x.add_argument("--sequence-length", type=int_at_least(1), default=None, metavar="PLACES",
                   help="matcher sequence length to store, in places (bins); default: the model's, else none "
                        f"(a map without one runs at {DEFAULT_SEQUENCE_LENGTH})")
    x.add_argument("--reference", metavar="DIR", help="the model's reference frames, to calibrate the place responses")
    x.add_argument("--csv", metavar="FILE", help="frame order of --reference")
    x = command(ms, "choose", "choose the map kind and matcher for a route from a labelled repeat of it",
                "Localise one repeat of the route (frames with --ground-truth, or an event recording with "
                "--positions) with every --map and every online matcher (paced, flexible, diagonal), at one "
                "sequence length, chip numerics by default; print Recall@1, PR-AUC and recall at 100 % precision "
                "of each, and write the choice to --out: the first --map's own matcher, unless other pipelines do "
                "better than it in more blocks of L queries than they do worse, beyond chance (one-sided sign test "
                "at 5 %); then the one of those with the highest Recall@1. The map is written set to that matcher "
                "and length, the table kept in its metadata (training.chosen). No map kind or matcher wins on every "
                "kind of route; a repeat of your own can say which wins on yours. Choose on one repeat, report on "
                "another.")
    x.add_argument("--map", action="append", required=True, metavar="MAP",
                   help="a .lensmap of the route (repeat for each map kind, e.g. lensd train --model template "
                        "and --model stdp on the same drive; the first is the default: it stays unless beaten beyond chance)")
    x.add_argument("--out", required=True, metavar="MAP", type=out_file, help="the .lensmap to write")
    x.add_argument("--query", metavar="DIR", help="the repeat's frames (or --events FILE)")
    x.add_argument("--csv", metavar="FILE", help="frame order of --query (Image_name,index); default: name order")
    add_truth_arguments(x)
    teach.add_query_recording_arguments(x)
    x.add_argument("--sequence-length", type=int_at_least(0), default=0, metavar="PLACES",
                   help="the sequence length to compare at and store; 0 (default): the first map's")
    x.add_argument("--numerics", choices=("float", "chip"), default="chip",
                   help="chip: Speck2f integer inference (the software Speck on --events); float: the float network")
    x.add_argument("--json", action="store_true", help="print the table and the choice as one JSON object on stdout")
    x.set_defaults(func=cmd_map_choose)
    mp.set_defaults(func=cmd_map, _parser=mp)

    from lensd.maps.demo import DEMO_SECONDS, DEMO_SEED, MIN_SECONDS

    d = command(sub, "demo-data", "write a synthetic route pair, its ground truth and a trained map",
                "Generate the synthetic demo route (a mapping and a localisation drive of one street, rendered "
                "through a simulated 128x128 DVS): events, 10x10 PNG frames, CSVs, ground truth, place positions "
                "and a map trained on the reference drive, in OUTDIR (created; its parent must exist).")
    d.add_argument("outdir", metavar="OUTDIR", type=out_dir, help="directory to write (created if missing)")
    d.add_argument("--seconds", type=number_at_least(MIN_SECONDS), default=DEMO_SECONDS, metavar="S",
                   help=f"length of the reference drive in seconds, one place per second (at least {MIN_SECONDS})")
    d.add_argument("--seed", type=int_at_least(0), default=DEMO_SEED, help="route seed (integer >= 0)")
    d.set_defaults(func=cmd_demo_data)

    return ms
