"""The ``lensd`` command line: train, eval, map, demo-data, run, watch, status.

One top-level handler (:func:`main`) turns every :class:`lensd.errors.LensdError` into one
line on stderr and the error's exit code, and any other exception (a bug) into one line
and exit 70; ``LENSD_DEBUG=1`` adds the traceback. Option values are checked when they are
parsed (argparse ``type=``), so a bad one is refused with exit 2 before any work starts.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np

from lensd.errors import EX_INTERRUPTED, EX_SOFTWARE, EX_USAGE, EXIT_CODES, LensdError, OutputError, UsageError, describe
from lensd.cli.text import printable


def _progress_wanted(stream) -> bool:
    """Progress only for a person watching: a terminal, not a pipe, a file or the journal."""
    if os.environ.get("JOURNAL_STREAM") or os.environ.get("LENSD_NO_PROGRESS"):
        return False
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class Progress:
    """Progress of a long step on stderr: a bar (``__call__(done, total, what)``) or a
    counted status line (:meth:`stage`), redrawn in place on one line. Nothing at all
    unless stderr is a terminal (or ``enabled=True``): a pipe, a log file and systemd's
    journal get no progress noise."""

    def __init__(self, enabled: bool | None = None, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = _progress_wanted(self.stream) if enabled is None else enabled
        self._last = 0.0
        self._open = False  # a line is drawn and not yet ended

    def _write(self, text: str, end: bool) -> None:
        cols = shutil.get_terminal_size((80, 24)).columns
        self.stream.write("\r" + text[: max(10, cols - 1)] + "\x1b[K" + ("\n" if end else ""))
        self.stream.flush()
        self._open = not end

    def __call__(self, done: int, total: int, what: str = "") -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if done < total and now - self._last < 0.1:
            return
        self._last = now
        width = 30
        k = int(width * done / max(total, 1))
        self._write(f"{what:8s} [{'#' * k}{'.' * (width - k)}] {done}/{total}", done >= total)

    def stage(self, index: int, total: int, what: str) -> None:
        """``[index/total] what`` — for steps that have no count of their own."""
        if self.enabled:
            self._write(f"[{index}/{total}] {what}", False)

    def done(self) -> None:
        """Erase an unfinished line (before the step's own output)."""
        if self.enabled and self._open:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._open = False


def _fail(msg: str, code: int = EX_USAGE) -> int:
    print(f"lensd: {printable(msg)}", file=sys.stderr)
    return code


# --- option values: checked at parse time, refused with exit 2 and one line ---------------------

def _int_at_least(lo: int, what: str = "an integer"):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{text} is too small: must be an integer >= {lo}")
        return v
    parse.__name__ = f"integer >= {lo}"
    return parse


def _number_at_least(lo: float, *, strict: bool = False):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not np.isfinite(v) or v < lo or (strict and v == lo):
            raise argparse.ArgumentTypeError(f"{text} is out of range: must be a number {'>' if strict else '>='} {lo:g}")
        return v
    parse.__name__ = "number"
    return parse


def _features(text: str):
    if text == "auto":
        return text
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither 'auto' nor an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text}: a map needs at least 1 feature neuron")
    return v


def _existing_parent(p: Path) -> Path:
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{str(p)!r}: directory {str(parent)!r} does not exist"
                                         + (" (it is a file)" if parent.exists() else ""))
    return parent


def _out_file(text: str) -> str:
    """An output file: its directory must exist (lensd does not invent directories), and
    it must not be a directory itself."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file name")
    _existing_parent(p)
    return text


def _out_dir(text: str) -> str:
    """An output directory: an existing one, or a new one in an existing directory."""
    p = Path(text)
    if p.exists():
        if not p.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory")
        return text
    _existing_parent(p)
    return text


def _out_prefix(text: str) -> str:
    """A file-name prefix (``out/sim`` -> ``out/sim.lens.npy``): its directory must exist."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file-name prefix inside it ({text.rstrip('/')}/sim)")
    _existing_parent(p)
    return text


def _save(what: str, path, write) -> None:
    try:
        write()
    except OSError as e:
        raise OutputError(f"cannot write {what} {str(path)!r}: {e.strerror or e}") from None


# --- train ------------------------------------------------------------------------------

def cmd_train(a) -> int:
    from lensd.io import dataset
    from lensd.io import mapfile
    from lensd.core import pipeline
    from lensd.core.network import TrainConfig

    if a.events:  # teach and repeat: a map from an event recording (lensd/teach_cli.py)
        if a.loop:
            raise UsageError("--loop is for maps from frames so far (with --events it would be ignored)")
        return _teach_cli().cmd_train_events(a)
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
    _save("the map", a.out, lambda: mapfile.save(m, a.out))
    if not a.quiet:
        print(f"trained {m.shape[0]}-{m.shape[1]}-{m.shape[2]} in {m.training['train_seconds']:.2f} s; "
              f"map {m.map_id} -> {a.out}; {'fits' if fit.fits else 'does NOT fit'} on Speck2f")
        if not fit.fits:
            print(fit.describe())
    return 0


def _fit(m):
    from lensd.core.chip import check_chip_fit

    return check_chip_fit(m.chip, m.preprocessing)


# --- eval -------------------------------------------------------------------------------

def _input_counts(m, directory, csv_path):
    from lensd.io import dataset

    frames = dataset.load_frames(directory, csv_path, preprocessing=m.preprocessing)
    counts = frames.reshape(len(frames), -1)
    scale = frame_scale(m)
    return counts if scale == 1.0 else counts / scale


def frame_scale(m) -> float:
    """How the map's PNG frames relate to its input units: ``lensd demo-data`` writes event
    counts x 8 as 8-bit frames of a map made from the counts themselves (the map records
    ``training.frame_scale``); maps trained from frames take them as they are (1)."""
    try:
        s = float(m.training.get("frame_scale", 1.0))
    except (TypeError, ValueError):
        return 1.0
    return s if math.isfinite(s) and s > 0 else 1.0


def evaluate_all(m, q_counts, gt, *, r_counts=None, tolerance=3, length=10, matcher="online",
                 numerics="chip", tolerance_mode="strict", progress=None, responses=None):
    """LENS (and SAD, given reference counts) figures: a dict of Evaluation and matrices.
    ``responses`` (Q, P) stands in for the map's responses to ``q_counts`` (e.g. the
    software Speck's counts on a query's events)."""
    from lensd.core import matching
    from lensd.core import metrics
    from lensd.core import pipeline

    truth = metrics.tolerance_truth(gt, tolerance, tolerance_mode)
    out = {}
    if progress:
        progress.stage(3, 4, f"LENS responses of {len(q_counts)} queries ({numerics} numerics)")
    resp = pipeline.responses(m, q_counts, numerics) if responses is None else responses
    singles = {"lens": pipeline.scores(m, resp, numerics)}
    if r_counts is not None:
        singles["sad"] = matching.standardise_rows(-matching.sad_distance(q_counts, r_counts))
    kind = matcher_kind(m, matcher)
    for name, single in singles.items():
        if progress:
            progress.stage(4, 4, f"{name.upper()} sequence matching (L={length}, {kind} matcher)")
        if kind == "offline":
            out[name] = pipeline.evaluate_sequence(single, truth, length, "offline")
            continue
        if name == "lens":  # the map's own matcher, gated on place-layer spike totals
            mt = matching.matcher_for_map(m, kind=kind, length=length, numerics=numerics)
            act = resp.sum(axis=1)
        elif kind in ("flexible", "paced"):  # SAD, same matcher, gated on the frames' event totals
            gate, usable = matching.activity_gate(np.asarray(r_counts, float).reshape(len(r_counts), -1).sum(axis=1))
            cls = matching.FlexibleMatcher if kind == "flexible" else matching.PacedMatcher
            mt = cls(single.shape[1], length, gate=gate, usable=usable)
            act = np.asarray(q_counts, float).reshape(len(q_counts), -1).sum(axis=1)
        else:
            mt, act = matching.OnlineMatcher(single.shape[1], length), None
        out[name] = pipeline.evaluate_sequence(single, truth, length, mt, activity=act)
    return out


def matcher_kind(m, matcher: str) -> str:
    """``--matcher``: auto (the map's own), diagonal (= online), flexible, paced, offline."""
    if matcher == "online":
        return "diagonal"
    if matcher == "auto":
        return str(m.matching.get("kind", "diagonal"))
    return matcher


def cmd_eval(a) -> int:
    from lensd.io import dataset
    from lensd.io import mapfile

    if a.events:  # a query recording, ground truth from positions (lensd/teach_cli.py)
        if a.track:
            raise UsageError("--track evaluates frame queries so far (with --events it would be ignored)")
        return _teach_cli().cmd_eval_events(a)
    if not a.query or not a.ground_truth:
        raise UsageError("eval needs --query DIR and --ground-truth GT.npy (frames), or --events FILE (a recording)")
    if a.plots:
        _matplotlib()  # before the work: --plots without matplotlib fails at once (69)
    progress = Progress()
    progress.stage(1, 4, f"loading {a.map}")
    m = mapfile.load(a.map)
    progress.stage(2, 4, f"loading query frames from {a.query}" + (f" and reference frames from {a.reference}" if a.reference else ""))
    q = _input_counts(m, a.query, a.csv)
    r = _input_counts(m, a.reference, a.reference_csv) if a.reference else None
    gt = dataset.load_ground_truth(a.ground_truth, len(q), m.shape[2])
    L = a.sequence_length or int(m.matching.get("sequence_length", 10))
    whose = "--sequence-length" if a.sequence_length else "the map's sequence length"
    if L > len(q):
        raise UsageError(f"{whose} {L} is longer than the {len(q)} queries: nothing to evaluate")
    if a.matcher == "offline" and L > m.shape[2]:
        raise UsageError(f"{whose} {L} is longer than the {m.shape[2]} reference places (offline matcher)")
    res = evaluate_all(m, q, gt, r_counts=r, tolerance=a.tolerance, length=L, matcher=a.matcher,
                       numerics=a.numerics, tolerance_mode=a.tolerance_mode, progress=progress)
    progress.done()
    ns = (1, 5, 10, 15, 20, 25)
    table = sys.stderr if a.json else sys.stdout  # with --json, stdout is the JSON alone
    print(printable(f"map {m.map_id} ({m.shape[0]}-{m.shape[1]}-{m.shape[2]}), {len(q)} queries x {m.shape[2]} references, "
                    f"L={L}, tolerance ±{a.tolerance} places ({a.tolerance_mode}), {a.matcher} matcher, {a.numerics} numerics"),
          file=table)
    print(f"{'':6s}" + "".join(f"{'R@' + str(n):>8s}" for n in ns) + f"{'PR-AUC':>8s}{'R@100P':>8s}", file=table)
    for name, (ev, _, _) in res.items():
        print(f"{name.upper():6s}" + "".join(f"{ev.recall[n]:8.3f}" for n in ns) + f"{ev.pr_auc:8.3f}{ev.recall_at_100p:8.3f}",
              file=table)
    if r is None:
        print("(SAD needs the reference frames: --reference DIR)", file=table)
    if a.save_similarity:
        for name, (_, seq, _) in res.items():
            path = f"{a.save_similarity}.{name}.npy"
            _save("the similarity matrix", path, lambda: np.save(path, seq))
        print(printable(f"similarity matrices: {a.save_similarity}.{{{','.join(res)}}}.npy"), file=table)
    if a.plots:
        title = _dataset_title(a, m)
        written = _plots(a.plots, res, L, matcher=a.matcher, tolerance=a.tolerance, mode=a.tolerance_mode, title=title)
        print(printable(f"plots: {', '.join(str(w) for w in written)}"), file=table)
    trk = _eval_track(a, m, q, gt, L, table) if a.track else None
    if a.json:
        obj = {name: ev.as_json() for name, (ev, _, _) in res.items()}
        obj.update(sequence_length=L, tolerance=a.tolerance, tolerance_mode=a.tolerance_mode, matcher=a.matcher,
                   numerics=a.numerics, queries=len(q), references=m.shape[2])
        if trk is not None:
            obj["lens"].update({k: v for k, v in trk["raw"].items() if k.startswith("error")})
            obj["track"] = trk["track"]
        print(json.dumps(obj))
    return 0


def _eval_track(a, m, q_counts, gt, L, table=sys.stdout) -> dict:
    """``lensd eval --track``: the pose track over the query sequence, fed by the map's own
    online matcher as the daemon runs it (an offline ``--matcher`` is not causal: the
    diagonal one then), beside that matcher's raw answers; prints a table, returns the figures."""
    from lensd.core import matching
    from lensd.core import pipeline
    from lensd.core import track

    track.filterpy_factory()  # MissingPackageError (exit 69) with the install line, before the work
    resp = pipeline.responses(m, q_counts, a.numerics)
    single = pipeline.scores(m, resp, a.numerics)
    spikes = resp.sum(axis=1) if a.numerics == "chip" else np.full(len(resp), np.inf)
    kind = matcher_kind(m, a.matcher)
    mt = matching.matcher_for_map(m, kind="diagonal" if kind == "offline" else kind, length=L, numerics=a.numerics)
    r = pipeline.evaluate_track(m, single, spikes, gt, L, tolerance=a.tolerance, matcher=mt, activity=resp.sum(axis=1))
    raw, t = r["raw"], r["track"]
    metres = "error_m" in t

    def err(d, key):
        e = d.get(key) or {}
        return f"{e.get('mean') if e.get('mean') is not None else '-':>8}{e.get('p95') if e.get('p95') is not None else '-':>8}"

    out = [f"pose track ({mt.kind if hasattr(mt, 'kind') else 'diagonal'} matcher, L={L}, tolerance ±{a.tolerance}; "
           "lost/initialising queries use the bin's estimate)",
           f"{'':8s}{'R@1':>8s}{'mean':>8s}{'p95':>8s}" + (f"{'mean m':>8s}{'p95 m':>8s}" if metres else "") + f"{'lost':>8s}",
           f"{'raw':8s}{raw['recall_at_1']:8.3f}{err(raw, 'error_places')}" + (err(raw, "error_m") if metres else ""),
           f"{'track':8s}{t['recall_at_1']:8.3f}{err(t, 'error_places')}" + (err(t, "error_m") if metres else "")
           + f"{t['lost_fraction']:8.3f}"]
    tk = t["tracked"]
    out.append(f"while tracking ({tk['queries']} queries): R@1 {tk['recall_at_1']} (raw {tk['raw_recall_at_1']}), "
               f"p95 {tk['error_places']['p95']} places (raw {tk['raw_error_places']['p95']}), "
               f"true place within 2 sigma {tk['within_2_sigma']}")
    for line in out:
        print(line, file=table)
    return r


def _dataset_title(a, m) -> str:
    """``data set: query vs reference`` from the directories (what a reader of the figure
    needs: ``brisbane-event-vpr: sunset1 vs sunset2``)."""
    q = Path(a.query).resolve()
    if not a.reference:
        return f"{q.parent.name}: {q.name} vs map {m.map_id[:8]}"
    r = Path(a.reference).resolve()
    if q.parent == r.parent:
        return f"{q.parent.name}: {q.name} vs {r.name}"
    return f"{q.parent.name}/{q.name} vs {r.parent.name}/{r.name}"


def _matplotlib():
    """pyplot with the file-only Agg backend, or MissingPackageError (exit 69)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        from lensd.errors import missing_package

        raise missing_package("--plots", "matplotlib", "tools") from None
    return plt


def _plots(outdir, res, L, *, matcher="online", tolerance=3, mode="strict", title="") -> list[Path]:
    """Similarity matrices (with the ground-truth band and a colour bar), PR and Recall@N
    curves as PNGs in ``outdir``; returns the files written.

    Axes are in the data's own indices: sequence row k of the online matcher is query
    k + L - 1 (the first L - 1 queries warm the matcher up); the offline matcher's valid
    region starts at query and reference L - 1.
    """
    plt = _matplotlib()
    from lensd.core.metrics import recall_at_n

    out = Path(outdir)
    try:
        out.mkdir(exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create the plot directory {str(out)!r}: {e.strerror or e}") from None
    q0 = L - 1
    r0 = L - 1 if matcher == "offline" else 0
    what = f"L={L}, tolerance ±{tolerance} places ({mode}), {matcher} matcher"
    sup = f"{title}: " if title else ""
    written: list[Path] = []

    def save(fig, name):
        path = out / name
        _save("the plot", path, lambda: fig.savefig(path, dpi=120))
        plt.close(fig)
        written.append(path)

    for name, (_, seq, aligned) in res.items():
        nq, nr = seq.shape
        fig, ax = plt.subplots(figsize=(8, 6.5))
        extent = (q0 - 0.5, q0 + nq - 0.5, r0 - 0.5, r0 + nr - 0.5)
        im = ax.imshow(seq.T, aspect="auto", cmap="viridis", origin="lower", extent=extent, interpolation="nearest")
        fig.colorbar(im, ax=ax, label="sequence score (higher = better match)")
        truth = np.asarray(aligned, dtype=float)
        big = max(nq, nr) > 300  # thinner marks where a pixel is smaller than a line
        if truth.any():
            ax.contour(np.arange(q0, q0 + nq), np.arange(r0, r0 + nr), truth.T, levels=[0.5],
                       colors="white", linewidths=0.5 if big else 0.8, alpha=0.8)
        best = seq.argmax(axis=1)
        qs = np.arange(q0, q0 + nq)
        hit = truth[np.arange(nq), best] > 0
        size = 2 if big else 6
        ax.scatter(qs[hit], best[hit] + r0, s=size, c="white", edgecolors="none", label="best match, correct")
        ax.scatter(qs[~hit], best[~hit] + r0, s=size + 2, c="red", edgecolors="none", label="best match, wrong")
        ax.plot([], [], c="white", lw=0.8, label=f"ground truth ±{tolerance}")
        ax.set_xlim(extent[0], extent[1]), ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel("query index"), ax.set_ylabel("reference place")
        leg = ax.legend(loc="upper left", fontsize=8, facecolor="0.3", labelcolor="white", framealpha=0.8)
        leg.get_frame().set_edgecolor("none")
        ax.set_title(f"{sup}{name.upper()} sequence scores\n{what}", fontsize=10)
        fig.tight_layout()
        save(fig, f"similarity_{name}.png")

    fig, ax = plt.subplots(figsize=(6.5, 5))
    for name, (ev, _, _) in res.items():
        ax.plot(ev.recall_curve, ev.precision_curve, label=f"{name.upper()} (AUC {ev.pr_auc:.3f})")
    ax.set_xlim(0, 1.0), ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall"), ax.set_ylabel("precision"), ax.grid(alpha=0.3), ax.legend(loc="lower left")
    ax.set_title(f"{sup}precision-recall\n{what}", fontsize=10)
    fig.tight_layout()
    save(fig, "pr_curve.png")

    fig, ax = plt.subplots(figsize=(6.5, 5))
    ns = list(range(1, 26))
    for name, (_, seq, aligned) in res.items():
        r = recall_at_n(seq, aligned, ns)
        ax.plot(ns, [r[n] for n in ns], marker=".", label=name.upper())
    ax.set_xlim(0, ns[-1] + 0.5), ax.set_ylim(0, 1.02)
    ax.set_xlabel("N (references retrieved)"), ax.set_ylabel("Recall@N"), ax.grid(alpha=0.3), ax.legend(loc="lower right")
    ax.set_title(f"{sup}Recall@N\n{what}", fontsize=10)
    fig.tight_layout()
    save(fig, "recall_at_n.png")
    return written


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
        _out_file(out)
        m = import_lens_pth(a.map, sequence_length=a.sequence_length)
        if a.reference:  # calibrate on the mapping traverse, as lensd's own maps are
            from lensd.core import pipeline

            pipeline.calibrate(m, _input_counts(m, a.reference, a.csv))
        _save("the map", out, lambda: mapfile.save(m, out))
        rep = _fit(m)
        print(printable(f"imported {a.map} -> {out}: map {m.map_id}, {m.shape[0]}-{m.shape[1]}-{m.shape[2]}, "
                        f"{'fits' if rep.fits else 'does NOT fit'} on Speck2f"))
        return 0
    a._parser.print_help()
    return EX_USAGE


# --- the Speck2f devkit: chip-config, devices, chip-check -------------------------------------

def cmd_chip_config(a) -> int:
    """``lensd map chip-config MAP [--json]``: the Speck2f configuration a map becomes."""
    from lensd.io import mapfile
    from lensd.devices import speck_config

    m = mapfile.load(a.map)
    try:
        desc = speck_config.build_config(m, pass_sensor_events=not a.replay)
    except speck_config.ChipConfigError as e:
        return _fail(f"map {m.map_id} cannot go on Speck2f: {e}", 1)
    desc["lensd"]["map_id"] = m.map_id
    if a.json:
        print(speck_config.to_json(desc, indent=None if a.compact else 1))
    else:
        print(f"map {m.map_id}: {m.shape[0]}-{m.shape[1]}-{m.shape[2]} on Speck2f")
        print(speck_config.summary(desc))
    return 0


def cmd_devices(a) -> int:
    """``lensd devices``: SynSense devkits on USB, and whether samna can drive them."""
    from lensd.config import load_config
    from lensd.devices import discovery

    cfg = load_config(a.config) if a.config else load_config(None)
    rep = discovery.report(cfg)
    if a.json:
        print(json.dumps(rep.as_dict(), indent=1))
    else:
        print(rep.describe())
    return 0 if rep.devices else 1


def cmd_chip_check(a) -> int:
    """``lensd chip-check --map MAP --events FILE``: the chip against the software Speck."""
    from lensd.io import mapfile
    from lensd.config import load_config
    from lensd.devices import chip_check
    from lensd.io.events import read_events

    cfg = load_config(a.config) if a.config else load_config(None)
    m = mapfile.load(a.map)
    ev = read_events(a.events)
    from lensd.errors import LensdError

    try:
        rep = chip_check.run(cfg, m, ev, seconds=a.seconds)
    except LensdError as e:  # no devkit, no samna, or it went away: say so (69)
        return _fail(str(e), e.exit_code)
    print(json.dumps(rep, indent=1) if a.json else chip_check.describe(rep))
    return 0 if rep["winner_agreement"] >= a.min_agreement else 1


def add_speck_arguments(sub, map_sub) -> None:
    x = command(map_sub, "chip-config", "print the Speck2f configuration a map becomes (samna's field names)",
                "Print what lensd sends to a Speck2f for MAP: dvs_layer, dvs_filter and cnn_layers (one per core, "
                "with core, dimensions, weights [out][in][x][y], thresholds, destinations, monitor_enable), in "
                "samna's field names. Pure: no devkit or samna needed. Exit 1 when the map cannot go on the chip.")
    x.add_argument("map", metavar="MAP", help="a .lensmap file")
    x.add_argument("--json", action="store_true", help="the whole configuration, weights included, as JSON")
    x.add_argument("--compact", action="store_true", help="with --json: on one line")
    x.add_argument("--replay", action="store_true",
                   help="as chip-check configures it: pass_sensor_events false (recorded events are written in)")
    x.set_defaults(func=cmd_chip_config)
    d = command(sub, "devices", "list SynSense devkits on USB and whether samna can drive them",
                "List USB devices with a SynSense vendor id (device.speck.vendor_ids: bus, address, ids, product "
                "string), say whether samna is installed and real (not PyPI's loader), and what to do when libusb "
                "is missing or permissions stop lensd reading the devkit. Exit 1 when no devkit is found.")
    d.add_argument("--config", metavar="FILE", help="TOML configuration (for device.speck.vendor_ids)")
    d.add_argument("--json", action="store_true", help="the findings as one JSON object")
    d.set_defaults(func=cmd_devices)
    c = command(sub, "chip-check", "run recorded events through the devkit and the software Speck; compare",
                "Feed a recording into a Speck2f devkit (through samna's input node, pass_sensor_events false) "
                "and through the software Speck, on the same map; report per-bin agreement of the place spike "
                "counts and of the winning place, and samna's warnings. Exit 69 without a devkit (or samna), "
                "1 when the winning place agrees in fewer bins than --min-agreement.")
    c.add_argument("--map", required=True, metavar="MAP", help="a .lensmap file")
    c.add_argument("--events", required=True, metavar="FILE", help="recorded sensor events (.npz, .npy, .csv, .aedat4)")
    c.add_argument("--config", metavar="FILE", help="TOML configuration (device.speck: which devkit, latency)")
    c.add_argument("--seconds", type=float, default=None, metavar="S", help="only the first S seconds of the recording")
    c.add_argument("--min-agreement", type=float, default=0.9, metavar="FRACTION",
                   help="exit 1 when the winning place agrees in fewer bins than this (default 0.9)")
    c.add_argument("--json", action="store_true", help="the report as one JSON object")
    c.set_defaults(func=cmd_chip_check)


# --- run and map push (the daemon and its admin client) ---------------------------------------

#: command-line option -> configuration key (None values: option not given)
_RUN_OVERRIDES = {
    "robot_id": "robot_id", "map": "map.file", "map_dir": "map.dir", "device": "device.backend",
    "listen": "zenoh.listen", "connect": "zenoh.connect", "speed": "device.sim.speed",
    "source": "device.sim.source", "source_path": "device.sim.path",
}
#: flags that set a configuration key to a fixed value when given
_RUN_FLAGS = {"no_scouting": ("zenoh.scouting", False), "allow_remote_load": ("map.allow_remote_load", True),
              "allow_teach": ("map.allow_teach", True),
              "loop": ("device.sim.loop", True)}


def _run_overrides(a) -> dict:
    """The named options and every ``--set KEY=VALUE``, as dotted configuration keys. A
    key given both ways is refused (which one was meant?)."""
    from lensd.config import parse_override

    o: dict = {}
    for opt, key in _RUN_OVERRIDES.items():
        v = getattr(a, opt)
        if v is not None and v != []:
            o[key] = list(v) if isinstance(v, list) else v
    for opt, (key, value) in _RUN_FLAGS.items():
        if getattr(a, opt):
            o[key] = value
    option_of = {key: "--" + opt.replace("_", "-") for opt, key in _RUN_OVERRIDES.items()}
    option_of.update({key: "--" + opt.replace("_", "-") for opt, (key, _) in _RUN_FLAGS.items()})
    named = set(o)
    for text in a.set or ():
        key, value = parse_override(text)
        if key in named:
            raise UsageError(f"--set {key}=... and {option_of[key]} both set {key}: give one")
        o[key] = value
    return o


def _config_path(a) -> str | None:
    """``--config``, else ``$LENSD_CONFIG`` (it must exist), else /etc/lensd/lensd.toml if
    it exists, else none (every key has a default)."""
    from lensd.config import default_config_path

    if a.config:
        return a.config
    p = default_config_path()
    return None if p is None else str(p)


def _demo_factory(progress: Progress):
    """The daemon's device factory, building the demo route where it will be needed and is
    not cached yet, with a log line saying so and a progress bar on a terminal (the daemon
    is on the bus, state ``starting``, meanwhile). Where only the demo map is needed, the
    device is opened once first, so a bad ``--source-path`` is said before the build."""
    from lensd.devices import choose_backend, open_device

    def build(cfg) -> None:
        import structlog

        from lensd.io import demo

        if demo.is_cached(seed=cfg.device.sim.seed):
            return
        log = structlog.get_logger("lensd.demo")
        log.info("building the demo route: first start only, then cached", seconds=demo.DEMO_SECONDS,
                 cache=str(demo.cache_dir()))
        t0 = time.monotonic()
        demo.demo_assets(seed=cfg.device.sim.seed, progress=progress)
        progress.done()
        log.info("demo route ready", build_s=round(time.monotonic() - t0, 1))

    def demo_map_needed(cfg) -> bool:
        d = Path(cfg.map.dir)
        return (not cfg.map.file and cfg.map.demo_if_empty
                and not (d.is_dir() and any(p.suffix == ".lensmap" for p in d.iterdir())))

    def factory(cfg):
        from lensd.io import demo

        sim = choose_backend(cfg)[0] == "sim"
        if sim and not demo.is_cached(seed=cfg.device.sim.seed):
            if cfg.device.sim.source == "synthetic":
                build(cfg)
            elif demo_map_needed(cfg):
                open_device(cfg).close()  # a bad source is said now, not after the build
                build(cfg)  # (and the device's replay clock starts after it, below)
        return open_device(cfg)

    return factory


def cmd_run(a) -> int:
    from lensd.config import load_config
    from lensd.daemon.service import Daemon
    from lensd.daemon.log import configure_logging

    overrides = _run_overrides(a)
    path = _config_path(a)
    cfg = load_config(path, overrides)  # ConfigError -> 78 in main()
    configure_logging(cfg.log.level, cfg.log.format)
    d = Daemon(cfg, path, overrides, device_factory=_demo_factory(Progress()))
    signal.signal(signal.SIGTERM, lambda *_: d.stop_requested.set())
    signal.signal(signal.SIGINT, lambda *_: d.stop_requested.set())
    signal.signal(signal.SIGHUP, lambda *_: d.reload_requested.set())
    return d.run()


def cmd_push(a) -> int:
    """``lensd map push MAP ROBOT_ID``: send a map to a daemon's map/load queryable."""
    from lensd.io import mapfile as mf
    from lensd.bus import protocol
    from lensd.bus.session import Bus
    from lensd.errors import EX_FAILURE, EX_UNAVAILABLE

    try:
        data = Path(a.file).read_bytes()
    except OSError as e:
        raise mf.MapError(f"{a.file}: {e.strerror or e}") from None
    try:
        mf.loads(data)  # refuse locally what the daemon would refuse
    except mf.MapError as e:
        raise mf.MapError(f"{a.file}: {e}") from None
    from lensd.config import client_zenoh_from_file

    # the daemon's default endpoint, no scouting; TLS and user/password from --config
    zc = client_zenoh_from_file(getattr(a, "config", None), tuple(a.connect or ()))
    where = ", ".join(zc.connect)
    with Bus.open(zc) as bus:
        replies = bus.get(protocol.key(zc.key_prefix, a.robot_id, protocol.KEY_MAP_LOAD), payload=data, timeout=a.timeout)
    if not replies:
        return _fail(f"no daemon {a.robot_id!r} answered map/load at {where} "
                     "(is it running there, with map.allow_remote_load on, and does its zenoh.access "
                     "let you load maps (map_loaders, map_loader_certs)?)", EX_UNAVAILABLE)
    r = replies[0]
    if not r.ok:
        return _fail(f"{a.robot_id} refused: {r.error_reason()}", EX_FAILURE)
    msg = r.decode(protocol.SCHEMA_MAP)
    what = f"map {msg['map_id']}" if msg.get("map_id") else a.file
    print(printable(f"{a.robot_id}: {what} {msg.get('event')}" + (f": {msg.get('reason')}" if msg.get("reason") else "")))
    return 0 if msg.get("event") == "loaded" else EX_FAILURE


def _existing_dir(text: str) -> str:
    p = Path(text)
    if not p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} " + ("is not a directory" if p.exists() else "does not exist"))
    return text


def _override(text: str) -> str:
    from lensd.config import ConfigError, parse_override

    try:
        parse_override(text)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def _add_run_arguments(sub, map_sub) -> None:
    from lensd.config import Config

    c = Config()
    r = command(sub, "run", "run the daemon (software Speck on the demo route by default)",
                "Run the place recognition daemon: open the device (a Speck2f, or the software Speck), load a map, "
                "localise once per bin and publish place, power and status on zenoh. With no configuration at all "
                "it builds a synthetic demo route on first start (cached) and localises on it.\n\n"
                "Configuration: --config FILE, else $LENSD_CONFIG, else /etc/lensd/lensd.toml if it exists; "
                "every key has a default (config/lensd.toml documents them). The options below and --set "
                "override single keys and are checked exactly like the file. SIGHUP reloads, SIGTERM/Ctrl-C "
                "finish the current bin and exit 0.")
    r.add_argument("--config", metavar="FILE", help="TOML configuration (default: $LENSD_CONFIG, else "
                   "/etc/lensd/lensd.toml if present, else none: every key has a default)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", type=_override,
                   help="set any configuration key, repeatable; VALUE is TOML (10, true, \"text\", [\"a\", \"b\"]) "
                        "or a bare string: --set matcher.top_k=3 --set robot_id=r7")
    r.add_argument("--robot-id", metavar="ID", help="this robot's name on the bus (robot_id; default: the hostname)")
    r.add_argument("--map", metavar="MAP", help="a .lensmap to load first (map.file)")
    r.add_argument("--map-dir", metavar="DIR", type=_existing_dir,
                   help=f"an existing directory of maps, watched for new ones (map.dir; default: {c.map.dir})")
    r.add_argument("--device", choices=("auto", "sim", "speck"),
                   help=f"auto: a Speck2f if one is plugged in, else the software Speck (device.backend; "
                        f"default: {c.device.backend})")
    r.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint to listen on, repeatable (zenoh.listen; default: {', '.join(c.zenoh.listen)})")
    r.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint (a router, a peer) to connect to, repeatable (zenoh.connect; default: none)")
    r.add_argument("--no-scouting", action="store_true",
                   help="multicast scouting off even where the configuration file turns it on "
                        f"(zenoh.scouting; default: {'on' if c.zenoh.scouting else 'off'})")
    r.add_argument("--speed", type=_number_at_least(0, strict=True), metavar="TIMES",
                   help=f"sim: replay speed, times real time (device.sim.speed; default: {c.device.sim.speed:g})")
    r.add_argument("--source", choices=("synthetic", "events", "frames"),
                   help=f"sim: what the software Speck replays (device.sim.source; default: {c.device.sim.source})")
    r.add_argument("--source-path", metavar="PATH",
                   help="sim: the event file (.npy, .npz, .csv, .aedat4) or frame directory for --source "
                        "events/frames (device.sim.path)")
    r.add_argument("--loop", action="store_true",
                   help="sim: replay the event source forever (device.sim.loop); without it the daemon stops, "
                        "exit 0, at the end of the recording")
    r.add_argument("--allow-remote-load", action="store_true",
                   help="serve map/load, so 'lensd map push' can swap maps (map.allow_remote_load)")
    r.add_argument("--allow-teach", action="store_true",
                   help="serve map/teach, so 'lensd teach' can record a route and build its map (map.allow_teach)")
    r.set_defaults(func=cmd_run)
    p = command(map_sub, "push", "send a map to a running daemon (needs map.allow_remote_load)",
                "Send a .lensmap to ROBOT_ID's map/load queryable and wait for the daemon's answer: exit 0 when "
                "it loaded the map, 1 when it refused it (the reason is printed), 69 when no daemon answered.")
    p.add_argument("file", metavar="MAP", help="the .lensmap to send")
    p.add_argument("robot_id", metavar="ROBOT_ID", help="the daemon's robot id (lensd watch shows it)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"the daemon's zenoh endpoint, repeatable (default: {c.zenoh.listen[0]}, the daemon's default)")
    p.add_argument("--config", metavar="FILE",
                   help="a lensd.toml whose [zenoh] section (connect, tls, auth, key_prefix) this client uses")
    p.add_argument("--timeout", type=_number_at_least(0, strict=True), default=10.0, metavar="S",
                   help="seconds to wait for the daemon's answer")
    p.set_defaults(func=cmd_push)


# --- demo-data ----------------------------------------------------------------------------

def cmd_demo_data(a) -> int:
    from lensd.io import demo
    from lensd.io import mapfile
    from lensd.io import synth

    out = Path(a.outdir)
    progress = Progress()
    pair = synth.generate_route(demo.route_config(a.seconds, a.seed), progress=progress)
    try:
        synth.write_route(pair, out, progress=progress)
    except OSError as e:
        raise OutputError(f"cannot write the demo route to {str(out)!r}: {e.strerror or e}") from None
    m = demo.train_route_map(pair, progress=progress)
    _save("the map", out / "demo.lensmap", lambda: mapfile.save(m, out / "demo.lensmap"))
    progress.done()
    print(printable(f"wrote the demo route to {out}: {len(pair.reference.events)} + {len(pair.query.events)} events, "
                    f"{pair.ground_truth.shape[1]} reference / {pair.ground_truth.shape[0]} query places, map {m.map_id}"))
    return 0


# --- watch and status ---------------------------------------------------------------------

def _open_client(args, command: str, err):
    from lensd.bus.session import Bus, BusError
    from lensd.config import DEFAULT_LISTEN, ConfigError
    from lensd.daemon.log import configure_logging
    from lensd.config import client_zenoh_from_file

    # stdout carries the table or the JSON stream: our own logs go to stderr.
    configure_logging("warning", "auto", stream=sys.stderr)
    try:
        # TLS, user/password and default endpoints from --config (lensd.config.client_zenoh)
        zcfg = client_zenoh_from_file(getattr(args, "config", None), tuple(args.connect or ()),
                                      scout=args.scout, prefix=args.prefix)
        args.prefix = zcfg.key_prefix
        return Bus.open(zcfg, None, args.prefix)
    except (ConfigError, BusError) as exc:
        where = ", ".join(args.connect or ()) or ("multicast scouting" if args.scout else DEFAULT_LISTEN)
        print(printable(f"lensd {command}: cannot reach {where}: {exc}"), file=err)
        return None


def _check_robot(args, command: str, err) -> bool:
    from lensd.config import robot_id_problem

    problem = args.robot != "all" and robot_id_problem(args.robot)
    if problem:
        print(printable(f"lensd {command}: robot id {args.robot!r} {problem}"), file=err)
    return not problem


class _Terminated(Exception):
    """SIGTERM while watching: unwind (restoring the terminal) and exit 0."""


def cmd_watch(args, out=None, err=None) -> int:
    """``lensd watch``: 0 when stopped (Ctrl-C, SIGTERM, --count, --duration), 1 when the
    bus cannot be reached, 2 for a bad robot id."""
    import queue

    from lensd.bus import protocol
    from lensd.cli import watch
    from lensd.config import DEFAULT_LISTEN

    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    if not _check_robot(args, "watch", err):
        return EX_USAGE
    bus = _open_client(args, "watch", err)
    if bus is None:
        return 1
    events: queue.Queue = queue.Queue()
    sel = "*" if args.robot == "all" else args.robot
    prefix = args.prefix
    screen = watch.Screen(out, tty=False if args.json else None)
    old_term = None

    def on_term(*_):
        raise _Terminated()

    try:
        old_term = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread (tests): Ctrl-C/SIGTERM are the caller's
        pass
    try:
        bus.subscribe(f"{prefix}/{sel}/**", lambda r: events.put(("sample", r)))
        bus.subscribe_liveliness(f"{prefix}/{sel}/{protocol.KEY_ALIVE}", lambda k, a: events.put(("alive", k, a)))
        for reply in bus.get(f"{prefix}/{sel}/*", timeout=2.0):
            if reply.ok and reply.key:
                events.put(("reply", reply))
        where = ", ".join(args.connect or ()) or ("scouting" if args.scout else DEFAULT_LISTEN)
        watch.watch_loop(events, watch.WatchState(prefix=prefix), as_json=args.json, count=args.count,
                         duration=args.duration, title=f"lensd watch {args.robot} ({where})", out=out, err=err,
                         screen=screen)
        return 0
    except (KeyboardInterrupt, _Terminated):
        return 0
    except BrokenPipeError:  # lensd watch --json | head
        watch.silence(out)
        return 0
    finally:
        screen.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        bus.close()


def cmd_status(args, out=None, err=None) -> int:
    """``lensd status``: 0 with at least one status, 1 with none in time."""
    from lensd.bus import protocol
    from lensd.cli import watch

    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    if not _check_robot(args, "status", err):
        return EX_USAGE
    bus = _open_client(args, "status", err)
    if bus is None:
        return 1
    try:
        sel = "*" if args.robot == "all" else args.robot
        replies = bus.get(f"{args.prefix}/{sel}/{protocol.KEY_STATUS}", timeout=args.timeout)
    finally:
        bus.close()
    found = watch.statuses(replies, err)
    if not found:
        print(f"lensd status: no status from {args.robot} within {args.timeout:g} s", file=err)
        return 1
    try:
        for i, (key, msg) in enumerate(found):
            if args.json:
                print(watch.json_line(key, msg), file=out)
            else:
                if i:
                    print(file=out)
                print("\n".join(watch.render_status(msg)), file=out)
        out.flush()
    except BrokenPipeError:
        watch.silence(out)
    return 0


# --- parser -------------------------------------------------------------------------------

def exit_codes_text() -> str:
    """The exit statuses, for every command's --help (from lensd.errors.EXIT_CODES)."""
    return "exit status:\n" + "\n".join(f"  {code:<4d}{text}" for code, text in EXIT_CODES.items())


class _Help(argparse.HelpFormatter):
    """Descriptions wrapped by paragraph, the exit-status epilog as written; every
    option's default shown, unless it has none worth showing (None, False, empty) or its
    help already says it."""

    def _fill_text(self, text, width, indent):
        if text.startswith("exit status:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return "\n\n".join(super(_Help, self)._fill_text(par, width, indent) for par in text.split("\n\n"))

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or "default" in text.lower() or action.default in (None, False, [], "", argparse.SUPPRESS):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


class _Parser(argparse.ArgumentParser):
    """argparse with lensd's error shape: one line (what is wrong, where to look), exit 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Help)
        kwargs.setdefault("epilog", exit_codes_text())
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(EX_USAGE, printable(f"{self.prog}: {message} (see '{self.prog} --help')") + "\n")


def command(sub, name: str, summary: str, description: str | None = None, **kw) -> argparse.ArgumentParser:
    """Add a subcommand with a one-line ``summary`` (in ``lensd --help``) and a
    ``description`` (in ``lensd NAME --help``); every command shows the exit codes."""
    return sub.add_parser(name, help=summary, description=description or summary[:1].upper() + summary[1:] + ".", **kw)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="lensd", description=(
        "Visual place recognition with LENS on a SynSense Speck2f: train and check place maps, "
        "run the daemon (on the chip or a software Speck), watch robots on the zenoh bus.\n\n"
        "Start with 'lensd run' (a demo route on the software Speck) and, in a second terminal, "
        "'lensd watch'. 'lensd COMMAND --help' describes each command."))
    p.add_argument("--version", action="version", version=f"lensd {__import__('lensd').__version__}")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", title="commands")

    t = command(sub, "train", "train a place map from a directory of event frames",
                "Train a LENS place map (one output neuron per frame = place) from a directory of event frames "
                "(8-bit PNG, one per place), quantise it for Speck2f and say whether it fits the chip.")
    t.add_argument("--reference", metavar="DIR", help="directory of the reference traverse's frames (or --events FILE)")
    t.add_argument("--csv", metavar="FILE", help="frame order (Image_name,index); default: name order")
    t.add_argument("--features", default="auto", type=_features, metavar="N|auto",
                   help="feature neurons; 'auto' (default): as many as fit on Speck2f, up to 200 (641 places: 64)")
    t.add_argument("--seed", type=_int_at_least(0), default=0, help="training seed")
    t.add_argument("--epochs-feat", type=_int_at_least(1), default=64, metavar="N", help="feature-layer (STDP) epochs")
    t.add_argument("--epochs-out", type=_int_at_least(1), default=128, metavar="N", help="place-layer (delta rule) epochs")
    t.add_argument("--input-size", type=_int_at_least(1), default=10, metavar="PIXELS",
                   help="side of the input grid, in pixels, for frames larger than it")
    t.add_argument("--sequence-length", type=_int_at_least(1), default=10, metavar="PLACES",
                   help="matcher sequence length stored in the map, in places (bins)")
    t.add_argument("--model", choices=("stdp", "template"), default="template",  # lensd.core.models.DEFAULT_KIND
                   help="map kind: fixed knee features with one-shot place templates (default), "
                        "or the paper's STDP network")
    t.add_argument("--out", required=True, metavar="MAP", type=_out_file,
                   help="the .lensmap to write (its directory must exist)")
    t.add_argument("--quiet", action="store_true", help="print nothing: no progress bar, no summary line")
    t.add_argument("--loop", action="store_true",
                   help="the route is closed (its end joins its start): stored in the map for the pose track")
    _teach_cli().add_train_arguments(t)
    t.set_defaults(func=cmd_train)

    e = command(sub, "eval", "evaluate a map on a query traverse (LENS and SAD)",
                "Localise every frame of a query traverse with a map (chip numerics by default) and report "
                "Recall@N, PR-AUC and recall at 100 % precision against a ground truth; with --reference also "
                "the SAD baseline on the same frames (with --events: --reference-events, the map's own drive). --json puts the figures alone on stdout (the table "
                "goes to stderr).")
    e.add_argument("--map", required=True, metavar="MAP", help="the .lensmap to evaluate")
    e.add_argument("--query", metavar="DIR", help="directory of the query traverse's frames (or --events FILE)")
    e.add_argument("--csv", metavar="FILE", help="frame order of --query (Image_name,index); default: name order")
    e.add_argument("--reference", metavar="DIR", help="reference frames, for the SAD baseline")
    e.add_argument("--reference-csv", metavar="FILE", help="frame order of --reference")
    e.add_argument("--ground-truth", metavar="GT.npy",
                   help="(queries x references) matrix, non-zero where a query was taken at a reference place")
    e.add_argument("--tolerance", type=_int_at_least(0), default=3, metavar="PLACES",
                   help="a match within this many places of a true one counts as correct")
    e.add_argument("--tolerance-mode", choices=("strict", "square"), default="strict",
                   help="strict: within the tolerance of the query's own true places; square: the original "
                        "LENS code's 2-D dilation (also a neighbouring query's)")
    e.add_argument("--sequence-length", type=_int_at_least(0), default=0, metavar="PLACES",
                   help="matcher sequence length in places (bins); 0 (default): the map's")
    e.add_argument("--matcher", choices=("auto", "diagonal", "flexible", "paced", "online", "offline"), default="auto",
                   help="auto: the map's own (paced for template maps, diagonal for STDP), the causal matcher "
                        "the daemon runs; paced: the teach pace unless the query earns the flexible one; "
                        "online = diagonal; offline: the paper's convolution")
    e.add_argument("--numerics", choices=("float", "chip"), default="chip",
                   help="chip: Speck2f integer inference; float: the trained float network")
    e.add_argument("--json", action="store_true", help="print the figures as one JSON object on stdout (table to stderr)")
    e.add_argument("--plots", metavar="OUTDIR", type=_out_dir,
                   help="write similarity matrices, PR and Recall@N curves as PNGs here (needs matplotlib: lensd[tools])")
    e.add_argument("--save-similarity", metavar="PREFIX", type=_out_prefix,
                   help="save the sequence score matrices as PREFIX.lens.npy (and PREFIX.sad.npy)")
    e.add_argument("--track", action="store_true",
                   help="also run the pose track over the queries (needs lensd[track]): Recall@1 and along-route "
                        "error with and without it, and the fraction of queries without a track")
    _teach_cli().add_eval_arguments(e)
    e.set_defaults(func=cmd_eval)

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
    x.add_argument("--sequence-length", type=_int_at_least(1), default=None, metavar="PLACES",
                   help="matcher sequence length to store, in places (bins); default: the model's, else 10")
    x.add_argument("--reference", metavar="DIR", help="the model's reference frames, to calibrate the place responses")
    x.add_argument("--csv", metavar="FILE", help="frame order of --reference")
    mp.set_defaults(func=cmd_map, _parser=mp)

    from lensd.io.demo import DEMO_SECONDS, DEMO_SEED, MIN_SECONDS

    d = command(sub, "demo-data", "write a synthetic route pair, its ground truth and a trained map",
                "Generate the synthetic demo route (a mapping and a localisation drive of one street, rendered "
                "through a simulated 128x128 DVS): events, 10x10 PNG frames, CSVs, ground truth, place positions "
                "and a map trained on the reference drive, in OUTDIR (created; its parent must exist).")
    d.add_argument("outdir", metavar="OUTDIR", type=_out_dir, help="directory to write (created if missing)")
    d.add_argument("--seconds", type=_number_at_least(MIN_SECONDS), default=DEMO_SECONDS, metavar="S",
                   help=f"length of the reference drive in seconds, one place per second (at least {MIN_SECONDS})")
    d.add_argument("--seed", type=_int_at_least(0), default=DEMO_SEED, help="route seed (integer >= 0)")
    d.set_defaults(func=cmd_demo_data)

    _register_optional(sub, ms)
    _add_watch_commands(sub)
    add_speck_arguments(sub, ms)
    return p


def _bus_arguments(p: argparse.ArgumentParser) -> None:
    from lensd.config import DEFAULT_LISTEN

    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"zenoh endpoint to connect to, repeatable (default: {DEFAULT_LISTEN}, the daemon's default)")
    p.add_argument("--scout", action="store_true", help="find robots by multicast scouting (peer mode) instead")
    p.add_argument("--prefix", default=None, help="key prefix (default: the --config file's, else lensd)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="a lensd.toml whose [zenoh] section (connect, tls, auth, key_prefix) this client uses")


def _add_watch_commands(sub) -> None:
    w = command(sub, "watch", "show the place estimates of one robot or all, live",
                "Live table of each robot's place, score, margin, pose, power and map, redrawn once a second "
                "(on a terminal in the alternate screen, restored on exit); --json streams every message as one "
                "JSON line instead (lensd's 'gpspipe -w').")
    w.add_argument("robot", nargs="?", default="all", help="robot id, or 'all' (default)")
    _bus_arguments(w)
    w.add_argument("--json", action="store_true", help="one JSON line per message instead of the table")
    w.add_argument("--count", type=_int_at_least(1), metavar="N", help="stop after N messages (default: never)")
    w.add_argument("--duration", type=_number_at_least(0, strict=True), metavar="S",
                   help="stop after S seconds (default: never)")
    w.set_defaults(func=cmd_watch)

    s = command(sub, "status", "ask a robot for its status once (exit 1 if no reply)",
                "Query <prefix>/<robot>/status and print it; exit 1 when no robot answers in time, so it doubles "
                "as a health check in scripts.")
    s.add_argument("robot", help="robot id, or 'all'")
    _bus_arguments(s)
    s.add_argument("--json", action="store_true", help="print the status message as JSON")
    s.add_argument("--timeout", type=_number_at_least(0, strict=True), default=3.0, metavar="S",
                   help="seconds to wait for replies")
    s.set_defaults(func=cmd_status)


def _register_optional(sub, map_sub) -> None:
    """The daemon and its admin client."""
    _add_run_arguments(sub, map_sub)
    _register_ros(sub)
    _register_install(sub)
    _teach_cli().add_arguments(sub, map_sub)


def _teach_cli():
    """Teach and repeat: record, train/eval --events, map extend, teach (lensd/teach_cli.py)."""
    from lensd.cli import teach as teach_cli

    return teach_cli

def _register_install(sub) -> None:
    """``lensd install`` / ``lensd uninstall`` (lensd/install.py)."""
    from lensd.cli import install

    install.add_arguments(sub)


def _register_ros(sub) -> None:
    """``lensd ros-echo`` (lensd.rosecho; rosbags is imported only when it runs)."""
    from lensd.cli import ros_echo as rosecho

    rosecho.add_arguments(sub)


def main(argv=None) -> int:
    """Run one command; every failure is one line on stderr and an exit code (see --help)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, or a bad option (already said, one line)
        return e.code if isinstance(e.code, int) else EX_USAGE
    if getattr(args, "func", None) is None:
        parser.print_help()
        return EX_USAGE
    return run_command(args.func, args)


def run_command(func, args) -> int:
    """Call ``func(args)``; map what it raises to one line on stderr and an exit code."""
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        print("lensd: interrupted", file=sys.stderr)
        return EX_INTERRUPTED
    except BrokenPipeError:
        from lensd.cli.watch import silence

        silence(sys.stdout)
        return 0
    except LensdError as e:
        _traceback_if_debug()
        return _fail(describe(e, 2000), e.exit_code)
    except Exception as e:  # noqa: BLE001 - a bug: one line, not a traceback on a user's terminal
        _traceback_if_debug()
        return _fail(f"internal error: {type(e).__name__}: {describe(e)} "
                     "(a bug in lensd; LENSD_DEBUG=1 shows the traceback)", EX_SOFTWARE)


def _traceback_if_debug() -> None:
    if os.environ.get("LENSD_DEBUG") == "1":
        import traceback

        traceback.print_exc()


if __name__ == "__main__":
    sys.exit(main())
