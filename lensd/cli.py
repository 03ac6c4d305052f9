"""The ``lensd`` command line: train, eval, map, demo-data, run, watch, status."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


class Progress:
    """A one-line progress bar on stderr (only on a terminal, or when forced)."""

    def __init__(self, enabled: bool | None = None):
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._last = 0.0

    def __call__(self, done: int, total: int, what: str = "") -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if done < total and now - self._last < 0.1:
            return
        self._last = now
        width = 30
        k = int(width * done / max(total, 1))
        sys.stderr.write(f"\r{what:8s} [{'#' * k}{'.' * (width - k)}] {done}/{total}")
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _fail(msg: str, code: int = 2) -> int:
    print(f"lensd: {msg}", file=sys.stderr)
    return code


# --- train ------------------------------------------------------------------------------

def cmd_train(a) -> int:
    from lensd import dataset, mapfile, pipeline
    from lensd.network import TrainConfig

    if a.model != "stdp" and a.features != "auto":
        print(f"note: --features sets the STDP network's feature layer; the {a.model} map ignores it "
              "(--model stdp for the paper's network)", file=sys.stderr)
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
        from lensd.chip import max_features

        features = max_features(counts.shape[1], len(counts), pre)
    else:
        features = int(a.features)
    cfg = TrainConfig(features=features, seed=a.seed, epochs_feat=a.epochs_feat, epochs_out=a.epochs_out)
    m = pipeline.make_map(
        counts, cfg, preprocessing=pre, input_scale=scale, sequence_length=a.sequence_length,
        source=f"lensd train {Path(a.reference).name}", progress=Progress(None if not a.quiet else False),
        model=a.model,
    )
    fit = _fit(m)
    mapfile.save(m, a.out)
    print(f"trained {m.shape[0]}-{m.shape[1]}-{m.shape[2]} in {m.training['train_seconds']:.2f} s; "
          f"map {m.map_id} -> {a.out}; {'fits' if fit.fits else 'does NOT fit'} on Speck2f")
    if not fit.fits:
        print(fit.describe())
    return 0


def _fit(m):
    from lensd.chip import check_chip_fit

    return check_chip_fit(m.chip, m.preprocessing)


# --- eval -------------------------------------------------------------------------------

def _input_counts(m, directory, csv_path):
    from lensd import dataset

    frames = dataset.load_frames(directory, csv_path, preprocessing=m.preprocessing)
    return frames.reshape(len(frames), -1)


def evaluate_all(m, q_counts, gt, *, r_counts=None, tolerance=3, length=10, matcher="online",
                 numerics="chip", tolerance_mode="strict"):
    """LENS (and SAD, given reference counts) figures: a dict of Evaluation and matrices."""
    from lensd import matching, metrics, pipeline

    truth = metrics.tolerance_truth(gt, tolerance, tolerance_mode)
    out = {}
    resp = pipeline.responses(m, q_counts, numerics)
    singles = {"lens": pipeline.scores(m, resp, numerics)}
    if r_counts is not None:
        singles["sad"] = matching.standardise_rows(-matching.sad_distance(q_counts, r_counts))
    kind = matcher_kind(m, matcher)
    for name, single in singles.items():
        if kind == "offline":
            out[name] = pipeline.evaluate_sequence(single, truth, length, "offline")
            continue
        if name == "lens":  # the map's own matcher, gated on place-layer spike totals
            mt = matching.matcher_for_map(m, kind=kind, length=length, numerics=numerics)
            act = resp.sum(axis=1)
        elif kind == "flexible":  # SAD, same matcher, gated on the frames' event totals
            gate, usable = matching.activity_gate(np.asarray(r_counts, float).reshape(len(r_counts), -1).sum(axis=1))
            mt = matching.FlexibleMatcher(single.shape[1], length, gate=gate, usable=usable)
            act = np.asarray(q_counts, float).reshape(len(q_counts), -1).sum(axis=1)
        else:
            mt, act = matching.OnlineMatcher(single.shape[1], length), None
        out[name] = pipeline.evaluate_sequence(single, truth, length, mt, activity=act)
    return out


def matcher_kind(m, matcher: str) -> str:
    """``--matcher``: auto (the map's own), diagonal (= online), flexible, offline."""
    if matcher == "online":
        return "diagonal"
    if matcher == "auto":
        return str(m.matching.get("kind", "diagonal"))
    return matcher


def cmd_eval(a) -> int:
    from lensd import dataset, mapfile

    m = mapfile.load(a.map)
    q = _input_counts(m, a.query, a.csv)
    r = _input_counts(m, a.reference, a.reference_csv) if a.reference else None
    gt = dataset.load_ground_truth(a.ground_truth, len(q), m.shape[2])
    L = a.sequence_length or int(m.matching.get("sequence_length", 10))
    res = evaluate_all(m, q, gt, r_counts=r, tolerance=a.tolerance, length=L, matcher=a.matcher,
                       numerics=a.numerics, tolerance_mode=a.tolerance_mode)
    ns = (1, 5, 10, 15, 20, 25)
    print(f"map {m.map_id} ({m.shape[0]}-{m.shape[1]}-{m.shape[2]}), {len(q)} queries x {m.shape[2]} references, "
          f"L={L}, tolerance ±{a.tolerance} ({a.tolerance_mode}), {a.matcher} matcher, {a.numerics} numerics")
    print(f"{'':6s}" + "".join(f"{'R@' + str(n):>8s}" for n in ns) + f"{'PR-AUC':>8s}{'R@100P':>8s}")
    for name, (ev, _, _) in res.items():
        print(f"{name.upper():6s}" + "".join(f"{ev.recall[n]:8.3f}" for n in ns) + f"{ev.pr_auc:8.3f}{ev.recall_at_100p:8.3f}")
    if r is None:
        print("(SAD needs the reference frames: --reference DIR)")
    if a.save_similarity:
        for name, (_, seq, _) in res.items():
            np.save(f"{a.save_similarity}.{name}.npy", seq)
    if a.plots:
        _plots(a.plots, res, L)
    if a.json:
        obj = {name: ev.as_json() for name, (ev, _, _) in res.items()}
        obj.update(sequence_length=L, tolerance=a.tolerance, tolerance_mode=a.tolerance_mode, matcher=a.matcher,
                   numerics=a.numerics, queries=len(q), references=m.shape[2])
        print(json.dumps(obj))
    return 0


def _plots(outdir, res, L) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("lensd: --plots needs matplotlib: pip install 'lensd[tools]'", file=sys.stderr)
        return
    from lensd.metrics import recall_at_n

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    for name, (_, seq, _) in res.items():
        fig, ax = plt.subplots(figsize=(7, 6))
        ax.imshow(seq.T, aspect="auto", cmap="viridis", origin="lower")
        best = seq.argmax(axis=1)
        ax.scatter(np.arange(len(best)), best, s=2, c="r", label="best match")
        ax.set_xlabel("query (after warm-up)"), ax.set_ylabel("reference place"), ax.legend()
        ax.set_title(f"{name.upper()} sequence scores, L={L}")
        fig.savefig(out / f"similarity_{name}.png", dpi=120), plt.close(fig)
    fig, ax = plt.subplots()
    for name, (ev, _, _) in res.items():
        ax.plot(ev.recall_curve, ev.precision_curve, label=f"{name.upper()} (AUC {ev.pr_auc:.2f})")
    ax.set_xlabel("recall"), ax.set_ylabel("precision"), ax.legend(), ax.set_title("Precision-recall")
    fig.savefig(out / "pr_curve.png", dpi=120), plt.close(fig)
    fig, ax = plt.subplots()
    ns = list(range(1, 26))
    for name, (_, seq, aligned) in res.items():
        r = recall_at_n(seq, aligned, ns)
        ax.plot(ns, [r[n] for n in ns], marker=".", label=name.upper())
    ax.set_xlabel("N"), ax.set_ylabel("Recall@N"), ax.legend(), ax.set_title("Recall@N")
    fig.savefig(out / "recall_at_n.png", dpi=120), plt.close(fig)


# --- map ----------------------------------------------------------------------------------

def cmd_map(a) -> int:
    from lensd import mapfile

    if a.map_cmd == "info":
        m = mapfile.load(a.map)
        print(json.dumps(mapfile.summary(m), indent=2, default=str))
        return 0
    if a.map_cmd == "check":
        m = mapfile.load(a.map)
        rep = _fit(m)
        print(f"map {m.map_id}: {m.shape[0]}-{m.shape[1]}-{m.shape[2]}")
        print(rep.describe())
        return 0 if rep.fits else 1
    if a.map_cmd == "import":
        from lensd.pth import import_lens_pth

        m = import_lens_pth(a.map, sequence_length=a.sequence_length)
        if a.reference:  # calibrate on the mapping traverse, as lensd's own maps are
            from lensd import pipeline

            pipeline.calibrate(m, _input_counts(m, a.reference, a.csv))
        out = a.out or str(Path(a.map).with_suffix(".lensmap").name)
        mapfile.save(m, out)
        rep = _fit(m)
        print(f"imported {a.map} -> {out}: map {m.map_id}, {m.shape[0]}-{m.shape[1]}-{m.shape[2]}, "
              f"{'fits' if rep.fits else 'does NOT fit'} on Speck2f")
        return 0
    return _fail(f"unknown map command {a.map_cmd!r}")


# --- run and map push (the daemon and its admin client) ---------------------------------------

#: command-line option -> configuration key (None values: option not given)
_RUN_OVERRIDES = {
    "robot_id": "robot_id", "map": "map.file", "map_dir": "map.dir", "device": "device.backend",
    "listen": "zenoh.listen", "connect": "zenoh.connect", "speed": "device.sim.speed",
    "source": "device.sim.source", "source_path": "device.sim.path",
}
#: flags that set a configuration key to a fixed value when given
_RUN_FLAGS = {"no_scouting": ("zenoh.scouting", False), "allow_remote_load": ("map.allow_remote_load", True),
              "loop": ("device.sim.loop", True)}


def _run_overrides(a) -> dict:
    o: dict = {}
    for opt, key in _RUN_OVERRIDES.items():
        v = getattr(a, opt)
        if v is not None and v != []:
            o[key] = list(v) if isinstance(v, list) else v
    for opt, (key, value) in _RUN_FLAGS.items():
        if getattr(a, opt):
            o[key] = value
    return o


def cmd_run(a) -> int:
    import signal

    from lensd.config import load_config
    from lensd.daemon import Daemon
    from lensd.log import configure_logging

    overrides = _run_overrides(a)
    cfg = load_config(a.config, overrides)  # ConfigError -> 78 in main()
    configure_logging(cfg.log.level, cfg.log.format)
    d = Daemon(cfg, a.config, overrides)
    signal.signal(signal.SIGTERM, lambda *_: d.stop_requested.set())
    signal.signal(signal.SIGINT, lambda *_: d.stop_requested.set())
    signal.signal(signal.SIGHUP, lambda *_: d.reload_requested.set())
    return d.run()


def client_zenoh(connect: list[str] | None):
    """The zenoh settings of lensd's clients (push, watch, status): the same endpoint the
    daemon listens on by default, no multicast scouting — so a client finds a daemon
    started with defaults, and never a stranger on the LAN."""
    from lensd.config import DEFAULT_LISTEN, ZenohConfig

    return ZenohConfig(mode="client", listen=(), connect=tuple(connect or (DEFAULT_LISTEN,)), scouting=False)


def cmd_push(a) -> int:
    """``lensd map push MAP ROBOT_ID``: send a map to a daemon's map/load queryable."""
    from lensd import mapfile as mf
    from lensd import protocol
    from lensd.bus import Bus
    from lensd.errors import EX_FAILURE, EX_UNAVAILABLE

    try:
        data = Path(a.file).read_bytes()
    except OSError as e:
        raise mf.MapError(f"{a.file}: {e.strerror or e}") from None
    mf.loads(data)  # refuse locally what the daemon would refuse
    zc = client_zenoh(a.connect)
    where = ", ".join(zc.connect)
    with Bus.open(zc) as bus:
        replies = bus.get(protocol.key(zc.key_prefix, a.robot_id, protocol.KEY_MAP_LOAD), payload=data, timeout=a.timeout)
    if not replies:
        return _fail(f"no daemon {a.robot_id!r} answered map/load at {where} "
                     "(is it running there, with map.allow_remote_load on?)", EX_UNAVAILABLE)
    r = replies[0]
    if not r.ok:
        return _fail(f"{a.robot_id} refused: {r.error_reason()}", EX_FAILURE)
    msg = r.decode(protocol.SCHEMA_MAP)
    print(f"{a.robot_id}: map {msg.get('map_id')} {msg.get('event')}" + (f": {msg.get('reason')}" if msg.get("reason") else ""))
    return 0 if msg.get("event") == "loaded" else EX_FAILURE


def _add_run_arguments(sub, map_sub) -> None:
    r = sub.add_parser("run", help="run the daemon (software Speck on the demo route by default)")
    r.add_argument("--config", help="TOML configuration (default: none; every key has a default)")
    r.add_argument("--robot-id")
    r.add_argument("--map", help="a .lensmap to load first")
    r.add_argument("--map-dir", help="directory of maps, watched for new ones")
    r.add_argument("--device", choices=("auto", "sim", "speck"))
    r.add_argument("--listen", action="append", metavar="ENDPOINT")
    r.add_argument("--connect", action="append", metavar="ENDPOINT")
    r.add_argument("--no-scouting", action="store_true", help="multicast scouting off")
    r.add_argument("--speed", type=float, help="sim: times real time")
    r.add_argument("--source", choices=("synthetic", "events", "frames"), help="sim: event source")
    r.add_argument("--source-path", help="sim: event file or frame directory")
    r.add_argument("--loop", action="store_true", help="sim: replay the event source forever")
    r.add_argument("--allow-remote-load", action="store_true", help="serve map/load")
    r.set_defaults(func=cmd_run)
    p = map_sub.add_parser("push", help="send a map to a running daemon (needs map.allow_remote_load)")
    p.add_argument("file", metavar="MAP")
    p.add_argument("robot_id")
    p.add_argument("--connect", action="append", metavar="ENDPOINT")
    p.add_argument("--timeout", type=float, default=10.0)
    p.set_defaults(func=cmd_push)


# --- parser -------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lensd", description="Visual place recognition with LENS on a Speck2f.")
    p.add_argument("--version", action="version", version=f"lensd {__import__('lensd').__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("train", help="train a place map from a directory of event frames")
    t.add_argument("--reference", required=True, metavar="DIR")
    t.add_argument("--csv", metavar="FILE", help="frame order (Image_name,index); default: name order")
    t.add_argument("--features", default="auto",
                   help="feature neurons; 'auto' (default): as many as fit on Speck2f, up to 200 (641 places: 64)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--epochs-feat", type=int, default=64)
    t.add_argument("--epochs-out", type=int, default=128)
    t.add_argument("--input-size", type=int, default=10, help="side of the input grid for frames larger than it")
    t.add_argument("--sequence-length", type=int, default=10, help="matcher sequence length stored in the map")
    t.add_argument("--model", choices=("stdp", "template"), default="template",  # models.DEFAULT_KIND
                   help="map kind: fixed knee features with one-shot place templates (default), or the paper's STDP network")
    t.add_argument("--out", required=True, metavar="MAP")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="evaluate a map on a query traverse (LENS and SAD)")
    e.add_argument("--map", required=True)
    e.add_argument("--query", required=True, metavar="DIR")
    e.add_argument("--csv", metavar="FILE")
    e.add_argument("--reference", metavar="DIR", help="reference frames, for the SAD baseline")
    e.add_argument("--reference-csv", metavar="FILE")
    e.add_argument("--ground-truth", required=True, metavar="GT.npy", help="(queries x references)")
    e.add_argument("--tolerance", type=int, default=3)
    e.add_argument("--tolerance-mode", choices=("strict", "square"), default="strict")
    e.add_argument("--sequence-length", type=int, default=0, help="0 = the map's")
    e.add_argument("--matcher", choices=("auto", "diagonal", "flexible", "online", "offline"), default="auto",
                   help="auto: the map's own (flexible for template maps, diagonal for STDP); online = diagonal")
    e.add_argument("--numerics", choices=("float", "chip"), default="chip")
    e.add_argument("--json", action="store_true")
    e.add_argument("--plots", metavar="OUTDIR")
    e.add_argument("--save-similarity", metavar="PREFIX")
    e.set_defaults(func=cmd_eval)

    mp = sub.add_parser("map", help="inspect, import, check or push place maps")
    ms = mp.add_subparsers(dest="map_cmd", required=True)
    for name, hlp in (("info", "show a map's metadata"), ("check", "check that a map fits on Speck2f")):
        x = ms.add_parser(name, help=hlp)
        x.add_argument("map")
    x = ms.add_parser("import", help="import an original LENS .pth model")
    x.add_argument("map", metavar="PTH")
    x.add_argument("--out", metavar="MAP")
    x.add_argument("--sequence-length", type=int, default=None)
    x.add_argument("--reference", metavar="DIR", help="the model's reference frames, to calibrate the place responses")
    x.add_argument("--csv", metavar="FILE", help="frame order of --reference")
    mp.set_defaults(func=cmd_map)
    _register_optional(sub, ms)
    return p


def _register_optional(sub, map_sub) -> None:
    """Subcommands that live beside their code (demo route, daemon, client)."""
    from lensd import demo, watch

    demo.add_arguments(sub)
    _add_run_arguments(sub, map_sub)
    watch.add_arguments(sub)
    _register_ros(sub)


def _register_ros(sub) -> None:
    """``lensd ros-echo`` (lensd.rosecho; rosbags is imported only when it runs)."""
    from lensd import rosecho

    rosecho.add_arguments(sub)


def main(argv=None) -> int:
    """Run one command; every error lensd raises on purpose becomes one line and its exit
    code (:mod:`lensd.errors`); anything else is a bug: one line, exit 70 (with the
    traceback only under ``LENSD_DEBUG=1``)."""
    import os

    from lensd.errors import EX_INTERRUPTED, EX_SOFTWARE, LensdError, describe

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except LensdError as e:
        return _fail(describe(e, 2000), e.exit_code)
    except KeyboardInterrupt:
        return EX_INTERRUPTED
    except Exception as e:  # noqa: BLE001 - the one place a bug meets the user
        if os.environ.get("LENSD_DEBUG"):
            raise
        return _fail(f"internal error: {type(e).__name__}: {describe(e, 500)} (LENSD_DEBUG=1 shows the traceback)",
                     EX_SOFTWARE)


if __name__ == "__main__":
    sys.exit(main())
