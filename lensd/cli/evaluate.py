"""``lensd eval``: a map on a query traverse, LENS and SAD, with plots and the pose track."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from lensd.cli import teach
from lensd.cli.common import Progress, add_truth_arguments, command, int_at_least, out_dir, out_prefix, save_output
from lensd.cli.text import printable
from lensd.core.experiences import n_places
from lensd.errors import OutputError, UsageError
from lensd.maps.evaluate import evaluate_all, frame_scale, matcher_kind

# --- eval -------------------------------------------------------------------------------

def _input_counts(m, directory, csv_path):
    from lensd.io import dataset

    frames = dataset.load_frames(directory, csv_path, preprocessing=m.preprocessing)
    counts = frames.reshape(len(frames), -1)
    scale = frame_scale(m)
    return counts if scale == 1.0 else counts / scale


def cmd_eval(a) -> int:
    from lensd.io import dataset, mapfile

    if a.events:  # a query recording, ground truth from positions (lensd/teach_cli.py)
        if a.track:
            raise UsageError("--track evaluates frame queries so far (with --events it would be ignored)")
        return teach.cmd_eval_events(a)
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
    gt = dataset.load_ground_truth(a.ground_truth, len(q), n_places(m))
    L = a.sequence_length or m.sequence_length
    whose = "--sequence-length" if a.sequence_length else "the map's sequence length"
    if L > len(q):
        raise UsageError(f"{whose} {L} is longer than the {len(q)} queries: nothing to evaluate")
    if a.matcher == "offline" and L > m.shape[2]:
        raise UsageError(f"{whose} {L} is longer than the {m.shape[2]} reference places (offline matcher)")
    res = evaluate_all(m, q, gt, r_counts=r, tolerance=a.tolerance, length=L, matcher=a.matcher,
                       numerics=a.numerics, tolerance_mode=a.tolerance_mode, progress=progress, gt_mode=a.gt_mode)
    progress.done()
    if a.matches:
        teach.save_matches(a, m, res, gt, a.tolerance, L)
    ns = (1, 5, 10, 15, 20, 25)
    table = sys.stderr if a.json else sys.stdout  # with --json, stdout is the JSON alone
    print(printable(f"map {m.map_id} ({m.shape[0]}-{m.shape[1]}-{m.shape[2]}), {len(q)} queries x {m.shape[2]} references, "
                    f"L={L}, tolerance ±{a.tolerance} places ({a.tolerance_mode}"
                    + (", paper ground truth" if a.gt_mode == "paper" else "") + f"), {a.matcher} matcher, {a.numerics} numerics"),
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
            save_output("the similarity matrix", path, lambda: np.save(path, seq))
        print(printable(f"similarity matrices: {a.save_similarity}.{{{','.join(res)}}}.npy"), file=table)
    if a.plots:
        title = _dataset_title(a, m)
        written = _plots(a.plots, res, L, matcher=a.matcher, tolerance=a.tolerance, mode=a.tolerance_mode, title=title)
        print(printable(f"plots: {', '.join(str(w) for w in written)}"), file=table)
    trk = _eval_track(a, m, q, gt, L, table) if a.track else None
    if a.json:
        obj = {name: ev.as_json() for name, (ev, _, _) in res.items()}
        obj.update(sequence_length=L, tolerance=a.tolerance, tolerance_mode=a.tolerance_mode, gt_mode=a.gt_mode,
                   matcher=a.matcher,
                   numerics=a.numerics, queries=len(q), references=n_places(m))
        if trk is not None:
            obj["lens"].update({k: v for k, v in trk["raw"].items() if k.startswith("error")})
            obj["track"] = trk["track"]
        print(json.dumps(obj))
    return 0


def _eval_track(a, m, q_counts, gt, L, table=sys.stdout) -> dict:
    """``lensd eval --track``: the pose track over the query sequence, fed by the map's own
    online matcher as the daemon runs it (an offline ``--matcher`` is not causal: the
    diagonal one then), beside that matcher's raw answers; prints a table, returns the figures."""
    from lensd.core import matching, track
    from lensd.maps import pipeline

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
        save_output("the plot", path, lambda: fig.savefig(path, dpi=120))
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




def add_arguments(sub) -> None:
    """``eval``."""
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
    add_truth_arguments(e)
    e.add_argument("--gt-mode", choices=("tolerance", "paper"), default="tolerance",
                   help="tolerance: a best match within the tolerance is correct (lensd's reading); paper: the "
                        "original LENS code's convention, to reproduce the paper's tables (the ground truth as given "
                        "is the hard truth, the tolerance band the soft one, set to the matrix minimum before ranking)")
    e.add_argument("--matches", metavar="FILE.csv", type=out_prefix,
                   help="write one row per query and method: query, method, best_place, score, margin, correct, "
                        "ground_truth (the query's own places, ';'-separated)")
    e.add_argument("--sequence-length", type=int_at_least(0), default=0, metavar="PLACES",
                   help="matcher sequence length in places (bins); 0 (default): the map's")
    e.add_argument("--matcher", choices=("auto", "diagonal", "flexible", "paced", "online", "offline"), default="auto",
                   help="auto: the map's own (paced for template maps, diagonal for STDP), the causal matcher "
                        "the daemon runs; paced: the teach pace unless the query earns the flexible one; "
                        "online = diagonal; offline: the paper's convolution")
    e.add_argument("--numerics", choices=("float", "chip"), default="chip",
                   help="chip: Speck2f integer inference; float: the trained float network")
    e.add_argument("--json", action="store_true", help="print the figures as one JSON object on stdout (table to stderr)")
    e.add_argument("--plots", metavar="OUTDIR", type=out_dir,
                   help="write similarity matrices, PR and Recall@N curves as PNGs here (needs matplotlib: lensd[tools])")
    e.add_argument("--save-similarity", metavar="PREFIX", type=out_prefix,
                   help="save the sequence score matrices as PREFIX.lens.npy (and PREFIX.sad.npy)")
    e.add_argument("--track", action="store_true",
                   help="also run the pose track over the queries (needs lensd[track]): Recall@1 and along-route "
                        "error with and without it, and the fraction of queries without a track")
    teach.add_eval_arguments(e)
    e.set_defaults(func=cmd_eval)

