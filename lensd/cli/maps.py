"""``lensd train``, ``lensd map info|check|import`` and ``lensd demo-data``."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lensd.core.matching import DEFAULT_SEQUENCE_LENGTH
from lensd.cli import teach
from lensd.cli.common import (
    Progress,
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
    m = pipeline.make_map(
        counts, cfg, preprocessing=pre, input_scale=scale, sequence_length=a.sequence_length,
        source=f"lensd train {Path(a.reference).name}", progress=progress,
        model=a.model,
    )
    if a.loop:  # a closed route: the pose track wraps from the last place to the first
        m.matching["loop"] = True
    fit = _fit(m)
    save_output("the map", a.out, lambda: mapfile.save(m, a.out))
    if not a.quiet:
        print(f"trained {m.shape[0]}-{m.shape[1]}-{m.shape[2]} in {m.training['train_seconds']:.2f} s; "
              f"map {m.map_id} -> {a.out}; {'fits' if fit.fits else 'does NOT fit'} on Speck2f")
        if not fit.fits:
            print(fit.describe())
    return 0


def _fit(m):
    from lensd.core.chip import check_chip_fit

    return check_chip_fit(m.chip, m.preprocessing)



# --- map ----------------------------------------------------------------------------------

def cmd_map(a) -> int:
    from lensd.io import mapfile

    if a.map_cmd == "info":
        m = mapfile.load(a.map)
        print(json.dumps(mapfile.summary(m), indent=2, default=str))  # ASCII JSON: control characters escaped
        return 0
    if a.map_cmd == "check":
        m = mapfile.load(a.map)
        rep = _fit(m)
        print(printable(f"map {m.map_id}: {m.shape[0]}-{m.shape[1]}-{m.shape[2]}"))
        print(printable(rep.describe(), keep_newlines=True))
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
    t.add_argument("--loop", action="store_true",
                   help="the route is closed (its end joins its start): stored in the map for the pose track")
    teach.add_train_arguments(t)
    t.set_defaults(func=cmd_train)

    mp = command(sub, "map", "inspect, import, check or push place maps",
                 "Place maps (.lensmap files): show their metadata, check that they fit on Speck2f, import an "
                 "original LENS .pth model, send one to a running daemon.")
    ms = mp.add_subparsers(dest="map_cmd", metavar="MAP_COMMAND", title="map commands")
    x = command(ms, "info", "show a map's metadata as JSON")
    x.add_argument("map", metavar="MAP", help="a .lensmap file")
    x = command(ms, "check", "check that a map fits on Speck2f (exit 1 if not)",
                "Report per-core memory use of a map's layers and the core each goes to, or why it does not fit; "
                "exit 1 when it does not fit.")
    x.add_argument("map", metavar="MAP", help="a .lensmap file")
    x = command(ms, "import", "import an original LENS .pth model",
                "Convert an original LENS model (.pth, a torch zip) to a .lensmap without torch: no pickle code runs.")
    x.add_argument("map", metavar="PTH", help="the .pth model file")
    x.add_argument("--out", metavar="MAP", help="the .lensmap to write; default: the .pth's name with .lensmap, here")
    x.add_argument("--sequence-length", type=int_at_least(1), default=None, metavar="PLACES",
                   help="matcher sequence length to store, in places (bins); default: the model's, else none "
                        f"(a map without one runs at {DEFAULT_SEQUENCE_LENGTH})")
    x.add_argument("--reference", metavar="DIR", help="the model's reference frames, to calibrate the place responses")
    x.add_argument("--csv", metavar="FILE", help="frame order of --reference")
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
