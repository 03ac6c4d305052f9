#!/usr/bin/env python3
"""Benchmark lensd on Brisbane Event VPR: sunset2 (641 reference places) -> sunset1 (724 queries).

    python tools/bench_brisbane.py [--data DIR] [--json] [--seeds N]

Trains a 49-63-641 map on sunset2 (``pipeline.make_map``, input_scale 1/255) and evaluates it
on sunset1 with a ground-truth tolerance of +/-3 places, in both tolerance readings
(``strict`` and ``square``, see :func:`lensd.core.metrics.tolerance_truth`), for sequence lengths
1, 4, 10, 30, with the offline and the online matcher, in float and chip numerics; the SAD
baseline (pixel-wise sum of absolute differences) goes through the same matchers. The
original LENS model shipped with the paper is evaluated twice: run exactly the original's way
(:func:`original_inference`: random rate code, sinabs-style IAF layers, raw spike counts as
the scores, offline matcher) and imported into lensd (``lensd.io.pth.import_lens_pth``) and run
through lensd's pipeline (calibrated, float and chip numerics). The default map kind
(template, :mod:`lensd.core.models`) is evaluated with its own flexible matcher, on the frames
(chip numerics) and on the event path (software Speck, rate-coded events).

Data: ``../shared/data/brisbane-event-vpr`` relative to the project root (or ``--data``);
nothing is copied into the project. ``--json`` prints every figure as one JSON object on the
last line. ``--seeds N`` retrains N seeds (0..N-1) and reports mean +/- std of Recall@1 at
L=30, online matcher, chip numerics.

Extending: every row is a :class:`Row` built by :func:`evaluate_single` from a single-bin
score matrix. To add rows (e.g. the software Speck driven by rate-coded events from the
frames), append a callable to :data:`EXTRA_ROWS`: it receives the :class:`Context` (data,
the trained map, the settings) and returns a list of rows, e.g.::

    def softspeck_rows(ctx):
        single = ...  # (724, 641) single-bin scores from SoftSpeck spike counts
        return [evaluate_single("LENS SoftSpeck", "chip", m, single, ctx) for m in MATCHERS]

    EXTRA_ROWS.append(softspeck_rows)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

DEFAULT_DATA = ROOT.parent / "shared" / "data"
LENGTHS = (1, 4, 10, 30)
MATCHERS = ("offline", "online")
NUMERICS = ("float", "chip")
TOLERANCE_MODES = ("strict", "square")
TOLERANCE = 3
PR_AUC_LENGTH = 30
ORIGINAL_MODEL = "lens-models/sunset2_LENS_IN49_FN63_DB641.pth"
ORIGINAL_RAW_OUT = "lens-reference-outputs/lens_sunset2_sunset1_raw_out.npy"


# ----- the original LENS inference ------------------------------------------------------------


def original_uniforms(steps: int = 250, inputs: int = 49, seed: int = 50) -> np.ndarray:
    """``torch.manual_seed(seed); torch.rand(steps, inputs)`` without torch.

    torch's CPU generator is MT19937 seeded like numpy's legacy seeding; ``torch.rand`` for
    float32 takes the low 24 bits of each 32-bit draw divided by 2^24 (matches torch on
    99.9996 % of entries).
    """
    bg = np.random.MT19937()
    bg._legacy_seeding(seed)
    raw = bg.random_raw(steps * inputs)
    return ((raw & 0xFFFFFF).astype(np.float32) / np.float32(2**24)).reshape(steps, inputs)


def original_inference(w_feat, w_out, frames_0_255, *, steps: int = 250, seed: int = 50) -> np.ndarray:
    """Output spike counts (N, P) of the original LENS inference (v0.1.1, CPU), float32.

    Pixel p = value / 255; rate code over ``steps`` steps, an input spike where U[t] < p,
    with one U (:func:`original_uniforms`) reused for every frame. Three integrate-and-fire
    layers (selection, feature, output), each per step: v += input; s = trunc(v) where
    v > 0 else 0 (several spikes per step allowed); v -= s; v = max(v, -1); threshold 1. The
    membrane state carries over from one frame to the next; trained thresholds are unused.

    ``w_feat`` is (F, I), ``w_out`` (P, F), ``frames_0_255`` (N, I) or (N, h, w).
    """
    w1 = np.asarray(w_feat, dtype=np.float32)
    w2 = np.asarray(w_out, dtype=np.float32)
    frames = np.asarray(frames_0_255, dtype=np.float64)
    frames = frames.reshape(len(frames), -1)
    n, n_in = frames.shape
    if w1.shape[1] != n_in or w2.shape[1] != w1.shape[0]:
        raise ValueError(f"weights {w1.shape}, {w2.shape} do not fit frames of {n_in} pixels")
    u = original_uniforms(steps, n_in, seed)
    p = (frames / 255.0).astype(np.float32)
    # Selection layer: its state starts at 0 and gets 0 or 1 per step, so it spikes exactly
    # when its input does and returns to 0: its output is its input spike train.
    spikes_in = (u[None, :, :] < p[:, None, :]).astype(np.float32).reshape(n * steps, n_in)
    # Feature layer: 63 neurons, sequential over every step of every frame.
    drive1 = spikes_in @ w1.T
    s1 = np.empty_like(drive1)
    v1 = np.zeros(w1.shape[0], np.float32)
    buf1 = np.empty_like(v1)
    for k in range(len(drive1)):
        v1 += drive1[k]
        np.trunc(np.maximum(v1, 0, out=buf1), out=buf1)
        v1 -= buf1
        np.maximum(v1, -1, out=v1)
        s1[k] = buf1
    # Output layer: one frame's drive at a time (the whole run would be 181k x 641 floats).
    v2 = np.zeros(w2.shape[0], np.float32)
    buf2 = np.empty_like(v2)
    acc = np.empty_like(v2)
    out = np.zeros((n, w2.shape[0]))
    w2t = w2.T.copy()
    for i in range(n):
        drive2 = s1[i * steps : (i + 1) * steps] @ w2t
        acc[:] = 0
        for t in range(steps):
            v2 += drive2[t]
            np.trunc(np.maximum(v2, 0, out=buf2), out=buf2)
            v2 -= buf2
            np.maximum(v2, -1, out=v2)
            acc += buf2
        out[i] = acc
    return out


# ----- data and evaluation ----------------------------------------------------------------------


@dataclass
class Brisbane:
    reference: np.ndarray  # (641, 49) uint8 values as float64, sunset2
    query: np.ndarray  # (724, 49), sunset1
    gt: np.ndarray  # (724, 641)
    data_dir: Path  # .../shared/data


def load_brisbane(data_dir: Path = DEFAULT_DATA) -> Brisbane:
    from lensd.io import dataset

    d = Path(data_dir) / "brisbane-event-vpr"
    r = dataset.load_frames(d / "sunset2", d / "sunset2.csv")
    q = dataset.load_frames(d / "sunset1", d / "sunset1.csv")
    gt = dataset.load_ground_truth(d / "ground_truth_sunset2_sunset1.npy", len(q), len(r))
    return Brisbane(r.reshape(len(r), -1), q.reshape(len(q), -1), gt, Path(data_dir))


@dataclass
class Row:
    """One method / numerics / matcher: Recall@1 per tolerance mode and L, PR-AUC at L=30."""

    method: str
    numerics: str
    matcher: str
    recall1: dict[str, dict[int, float]]  # mode -> L -> Recall@1
    pr_auc: dict[str, float]  # mode -> PR-AUC at PR_AUC_LENGTH

    def as_json(self) -> dict:
        return {
            "method": self.method,
            "numerics": self.numerics,
            "matcher": self.matcher,
            "recall1": {m: {str(k): round(v, 4) for k, v in d.items()} for m, d in self.recall1.items()},
            f"pr_auc_L{PR_AUC_LENGTH}": {m: round(v, 4) for m, v in self.pr_auc.items()},
        }


@dataclass
class Context:
    """What every row function gets: the data, the trained map and the settings."""

    data: Brisbane
    trained_map: object  # lensd.io.mapfile.PlaceMap
    lengths: tuple[int, ...] = LENGTHS
    tolerance: int = TOLERANCE
    truths: dict[str, np.ndarray] = field(default_factory=dict)  # mode -> widened truth

    def truth(self, mode: str) -> np.ndarray:
        from lensd.core.metrics import tolerance_truth

        if mode not in self.truths:
            self.truths[mode] = tolerance_truth(self.data.gt, self.tolerance, mode)
        return self.truths[mode]


def evaluate_sequence(single: np.ndarray, truth: np.ndarray, length: int, matcher: str):
    """Sequence-match one single-bin score matrix and evaluate it (Recall@1 only): the
    same alignment as ``lensd eval`` (:func:`lensd.maps.pipeline.evaluate_sequence`)."""
    from lensd.maps import pipeline

    return pipeline.evaluate_sequence(single, truth, length, matcher, ns=(1,))[0]


def evaluate_single(method: str, numerics: str, matcher: str, single: np.ndarray, ctx: Context) -> Row:
    """A table row for one (Q, R) single-bin score matrix (higher = better)."""
    recall: dict[str, dict[int, float]] = {}
    auc: dict[str, float] = {}
    for mode in TOLERANCE_MODES:
        recall[mode] = {}
        for length in ctx.lengths:
            ev = evaluate_sequence(single, ctx.truth(mode), length, matcher)
            recall[mode][length] = ev.recall[1]
            if length == PR_AUC_LENGTH:
                auc[mode] = ev.pr_auc
        if PR_AUC_LENGTH not in ctx.lengths:
            auc[mode] = evaluate_sequence(single, ctx.truth(mode), PR_AUC_LENGTH, matcher).pr_auc
    return Row(method, numerics, matcher, recall, auc)


def lens_scores(m, counts: np.ndarray, numerics: str) -> tuple[np.ndarray, float]:
    """Single-bin scores of a map on counts, and the inference seconds (responses only)."""
    from lensd.maps import pipeline

    t0 = time.perf_counter()
    resp = pipeline.responses(m, counts, numerics)
    dt = time.perf_counter() - t0
    return pipeline.scores(m, resp, numerics), dt


def train_map(data: Brisbane, seed: int = 0):
    """The 49-63-641 map on sunset2 and the seconds make_map took (train + quantise + calibrate)."""
    from lensd.core.network import TrainConfig
    from lensd.maps import pipeline

    t0 = time.perf_counter()
    m = pipeline.make_map(data.reference, TrainConfig(features=63, seed=seed), input_scale=1.0 / 255.0, model="stdp")
    return m, time.perf_counter() - t0


# ----- the rows -----------------------------------------------------------------------------------


def trained_rows(ctx: Context, times: dict) -> list[Row]:
    rows = []
    for numerics in NUMERICS:
        single, dt = lens_scores(ctx.trained_map, ctx.data.query, numerics)
        times[f"{numerics}_inference_s"] = round(dt, 3)
        rows += [evaluate_single("LENS lensd-trained", numerics, mt, single, ctx) for mt in MATCHERS]
    return rows


def sad_rows(ctx: Context, times: dict) -> list[Row]:
    from lensd.core import matching

    t0 = time.perf_counter()
    single = matching.standardise_rows(-matching.sad_distance(ctx.data.query, ctx.data.reference))
    times["sad_s"] = round(time.perf_counter() - t0, 3)
    return [evaluate_single("SAD", "pixels", mt, single, ctx) for mt in MATCHERS]


def original_rows(ctx: Context, times: dict, extra: dict) -> list[Row]:
    """The shipped LENS model: the original's way, and imported into lensd."""
    path = ctx.data.data_dir / ORIGINAL_MODEL
    if not path.is_file():
        extra["original"] = f"skipped: {path} absent"
        return []
    try:
        from lensd.io.pth import import_lens_pth
    except ImportError as e:  # lensd.pth may still be in progress
        extra["original"] = f"skipped: lensd.pth not importable ({e})"
        return []
    from lensd.maps import pipeline

    m = import_lens_pth(path)
    rows = []
    t0 = time.perf_counter()
    raw = original_inference(m.network.w_feat, m.network.w_out, ctx.data.query)
    times["original_inference_s"] = round(time.perf_counter() - t0, 3)
    shipped = ctx.data.data_dir / ORIGINAL_RAW_OUT
    if shipped.is_file():
        extra["original_vs_shipped_raw_out_equal_fraction"] = round(float((raw == np.load(shipped)).mean()), 6)
    # The original: raw spike counts are the scores, no calibration, offline matcher.
    rows.append(evaluate_single("LENS original, original's way", "float32", "offline", raw, ctx))
    t0 = time.perf_counter()
    pipeline.calibrate(m, ctx.data.reference)
    times["imported_calibrate_s"] = round(time.perf_counter() - t0, 3)
    for numerics in NUMERICS:
        single, _ = lens_scores(m, ctx.data.query, numerics)
        rows += [evaluate_single("LENS original, lensd pipeline", numerics, mt, single, ctx) for mt in MATCHERS]
    return rows


def softspeck_rows(ctx: Context, times: dict) -> list[Row]:
    """The event path: the software Speck driven by the paper's rate code of the frames.

    Each pixel spikes with probability = its intensity / 255 in each 1 ms step, 1000 steps
    per place, so a place brings ~1000/255 times its frame count in events. The trained
    network is quantised for that input rate and calibrated on the *reference* traverse's
    events through the same software Speck (what a map made on the robot would hold), then
    the query traverse's events are run (state carried across bins, as on the chip) and
    the per-bin output counts go through the online matcher.
    """
    import copy

    from lensd.core import chip
    from lensd.devices.sim import rate_coded_events

    m = copy.copy(ctx.trained_map)
    scale = 1000.0 / 255.0
    m.chip = chip.quantize(m.network, ctx.data.reference * scale)
    t0 = time.perf_counter()
    tr, ir = rate_coded_events(ctx.data.reference / 255.0, steps=1000, seed=1)
    tq, iq = rate_coded_events(ctx.data.query / 255.0, steps=1000, seed=2)
    times["rate_code_s"] = round(time.perf_counter() - t0, 3)
    t0 = time.perf_counter()
    out_r = chip.run_events(m.chip, tr, ir, len(ctx.data.reference)).astype(np.float64)
    out_q = chip.run_events(m.chip, tq, iq, len(ctx.data.query)).astype(np.float64)
    dt = time.perf_counter() - t0
    times["softspeck_s"] = round(dt, 3)
    times["softspeck_realtime_factor"] = round((len(out_r) + len(out_q)) / dt, 1)
    times["softspeck_input_events"] = int(len(tr) + len(tq))
    m.calibration = {"place_mean": out_r.mean(axis=0).astype(np.float32),
                     "place_std": np.maximum(out_r.std(axis=0), 1e-3).astype(np.float32)}
    from lensd.maps import pipeline

    single = pipeline.scores(m, out_q, "chip")
    return [evaluate_single("LENS software Speck, events", "chip", "online", single, ctx)]


def evaluate_made(method: str, numerics: str, label: str, single: np.ndarray, ctx: Context, make, activity) -> Row:
    """As :func:`evaluate_single` for a matcher object per length (``make(L)``), fed the
    per-bin ``activity`` (the flexible matcher's gate)."""
    from lensd.maps import pipeline

    recall: dict[str, dict[int, float]] = {}
    auc: dict[str, float] = {}
    for mode in TOLERANCE_MODES:
        recall[mode] = {}
        for length in sorted(set(ctx.lengths) | {PR_AUC_LENGTH}):
            ev = pipeline.evaluate_sequence(single, ctx.truth(mode), length, make(length), activity=activity)[0]
            if length in ctx.lengths:
                recall[mode][length] = ev.recall[1]
            if length == PR_AUC_LENGTH:
                auc[mode] = ev.pr_auc
    return Row(method, numerics, label, recall, auc)


def template_rows(ctx: Context, times: dict) -> list[Row]:
    """The default map kind (:mod:`lensd.core.models` template) with its own (flexible) matcher:
    chip numerics on the frames, and the event path as :func:`softspeck_rows` (the paper's
    rate code, the chain quantised for that input rate and calibrated on the reference
    traverse's events through the same software Speck, query events run with state carried
    across bins)."""
    from lensd.core import chip, matching, models
    from lensd.devices.sim import rate_coded_events
    from lensd.maps import pipeline

    t0 = time.perf_counter()
    m = pipeline.make_map(ctx.data.reference, model="template")
    times["template_make_map_s"] = round(time.perf_counter() - t0, 3)
    resp = pipeline.responses(m, ctx.data.query, "chip")
    rows = [evaluate_made("template (default kind)", "chip", "flexible", pipeline.scores(m, resp, "chip"), ctx,
                          lambda L: matching.matcher_for_map(m, kind="flexible", length=L), resp.sum(axis=1))]
    scale = 1000.0 / 255.0
    net = models.train_template(ctx.data.reference * scale)
    m.network, m.chip = net, models.quantize_chain(net, ctx.data.reference * scale)
    tr, ir = rate_coded_events(ctx.data.reference / 255.0, steps=1000, seed=1)
    tq, iq = rate_coded_events(ctx.data.query / 255.0, steps=1000, seed=2)
    t0 = time.perf_counter()
    pipeline.calibrate_events(m, tr, ir, len(ctx.data.reference))
    out_q = chip.run_events(m.chip, tq, iq, len(ctx.data.query)).astype(np.float64)
    times["template_softspeck_s"] = round(time.perf_counter() - t0, 3)
    rows.append(evaluate_made("template software Speck, events", "chip", "flexible", pipeline.scores(m, out_q, "chip"),
                              ctx, lambda L: matching.matcher_for_map(m, kind="flexible", length=L), out_q.sum(axis=1)))
    return rows


#: Hook for more rows: callables ``f(ctx: Context) -> list[Row]``, run after the built-in
#: rows, each row appearing in the table and the JSON like the others.
EXTRA_ROWS: list[Callable[[Context], list[Row]]] = []


def seed_study(data: Brisbane, n: int, ctx: Context, first_map=None) -> dict:
    """Recall@1 at L=30, online matcher, chip numerics, for seeds 0..n-1: per mode mean and
    sample standard deviation (ddof=1)."""
    vals: dict[str, list[float]] = {mode: [] for mode in TOLERANCE_MODES}
    for seed in range(n):
        m = first_map if (seed == 0 and first_map is not None) else train_map(data, seed)[0]
        single, _ = lens_scores(m, data.query, "chip")
        for mode in TOLERANCE_MODES:
            vals[mode].append(evaluate_sequence(single, ctx.truth(mode), 30, "online").recall[1])
    return {
        mode: {"values": [round(v, 4) for v in vs], "mean": round(float(np.mean(vs)), 4),
               "std": round(float(np.std(vs, ddof=1)) if len(vs) > 1 else 0.0, 4)}  # sample std
        for mode, vs in vals.items()
    }


# ----- report ---------------------------------------------------------------------------------------


def format_table(rows: list[Row], lengths=LENGTHS) -> str:
    lines = []
    for mode in TOLERANCE_MODES:
        lines.append(f"Recall@1, tolerance ±{TOLERANCE} ({mode})")
        head = f"{'method':32s} {'numerics':8s} {'matcher':8s}" + "".join(f"{'L=' + str(k):>8s}" for k in lengths)
        head += f"{'AUC@' + str(PR_AUC_LENGTH):>9s}"
        lines.append(head)
        lines.append("-" * len(head))
        for r in rows:
            lines.append(
                f"{r.method:32s} {r.numerics:8s} {r.matcher:8s}"
                + "".join(f"{r.recall1[mode][k]:8.3f}" for k in lengths)
                + f"{r.pr_auc[mode]:9.3f}"
            )
        lines.append("")
    return "\n".join(lines)


def run(data_dir: Path, seeds: int = 1, out=print) -> dict:
    t_start = time.perf_counter()
    data = load_brisbane(data_dir)
    out(f"Brisbane Event VPR: {len(data.reference)} references (sunset2) -> {len(data.query)} queries (sunset1)")
    times: dict[str, float] = {}
    extra: dict[str, object] = {}
    m, t_make = train_map(data, seed=0)
    times["train_s"] = float(m.training["train_seconds"])
    times["make_map_s"] = round(t_make, 3)  # train + quantise + calibrate (chip and float)
    ctx = Context(data, m)
    rows = trained_rows(ctx, times) + sad_rows(ctx, times) + original_rows(ctx, times, extra)
    rows += softspeck_rows(ctx, times)
    rows += template_rows(ctx, times)
    for fn in EXTRA_ROWS:
        rows += fn(ctx)
    out(format_table(rows))
    if "original_vs_shipped_raw_out_equal_fraction" in extra:
        out(f"original_inference vs shipped raw outputs: {100 * extra['original_vs_shipped_raw_out_equal_fraction']:.4f} % of entries equal")
    for k, v in extra.items():
        if isinstance(v, str):
            out(f"{k}: {v}")
    result: dict[str, object] = {
        "data": str(data.data_dir),
        "queries": len(data.query),
        "references": len(data.reference),
        "network": list(m.shape),
        "tolerance": TOLERANCE,
        "lengths": list(LENGTHS),
        "rows": [r.as_json() for r in rows],
        "times": times,
        **extra,
    }
    if seeds > 1:
        st = seed_study(data, seeds, ctx, first_map=m)
        result["seeds"] = {"n": seeds, "metric": "Recall@1 L=30 online chip", **st}
        for mode in TOLERANCE_MODES:
            out(f"{seeds} seeds, Recall@1 L=30 online chip ({mode}): {st[mode]['mean']:.3f} ± {st[mode]['std']:.3f} "
                f"(mean ± sample std) {st[mode]['values']}")
    times["total_s"] = round(time.perf_counter() - t_start, 3)
    out(
        f"times: train {times['train_s']:.2f} s (make_map incl. quantise + calibrate {times['make_map_s']:.2f} s); "
        f"inference of {len(data.query)} frames: chip {times['chip_inference_s']:.2f} s, float {times['float_inference_s']:.3f} s"
        + (f"; original's way {times['original_inference_s']:.2f} s" if "original_inference_s" in times else "")
        + f"; total {times['total_s']:.1f} s"
    )
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help=f"shared data directory (default {DEFAULT_DATA})")
    ap.add_argument("--json", action="store_true", help="print all figures as one JSON object on the last line")
    ap.add_argument("--seeds", type=int, default=1, help="retrain this many seeds for Recall@1 mean ± std")
    a = ap.parse_args(argv)
    if not (a.data / "brisbane-event-vpr").is_dir():
        print(f"bench_brisbane: Brisbane data not found: {a.data / 'brisbane-event-vpr'} is absent "
              "(expected ../shared/data relative to the project root, or pass --data DIR)", file=sys.stderr)
        return 2
    if a.seeds < 1:
        print("bench_brisbane: --seeds must be >= 1", file=sys.stderr)
        return 2
    result = run(a.data, a.seeds)
    if a.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
