"""Glue of the numerical core: frames in, a map out; a map and frames in, scores out.

Everything here works on arrays; the command line, the benchmarks and the daemon call it.
"""
from __future__ import annotations

import time

import numpy as np

from lensd import chip as chipmod
from lensd import matching, models
from lensd.mapfile import Place, PlaceMap, Preprocessing
from lensd.network import TrainConfig, infer, train

NUMERICS = ("float", "chip")


def responses(m: PlaceMap, counts: np.ndarray, numerics: str = "chip") -> np.ndarray:
    """Output responses (N, P) of the map's network to event counts (N, I)."""
    if numerics == "float":
        if isinstance(m.network, models.ChainNetwork):
            return models.infer_chain(m.network, counts)
        return infer(m.network, counts)
    if numerics == "chip":
        return chipmod.run_frames(m.chip, np.rint(np.asarray(counts)).astype(np.int64)).astype(np.float64)
    raise ValueError(f"numerics must be one of {NUMERICS}, got {numerics!r}")


def calibrate(m: PlaceMap, reference_counts: np.ndarray) -> None:
    """Store each place neuron's response mean and spread over the mapping traverse.

    The matcher measures a neuron's count against its own usual response (see
    :func:`lensd.matching.place_scores`); computed once here, from the reference data only,
    so localisation stays causal. Kept per numerics, since chip counts and float activity
    differ in scale.
    """
    for numerics, prefix in (("chip", ""), ("float", "float_")):
        r = responses(m, reference_counts, numerics)
        store_calibration(m, r, prefix)


def store_calibration(m: PlaceMap, r: np.ndarray, prefix: str = "") -> None:
    """Calibration from the map traverse's own responses ``r`` (N bins = N places, P).

    Every kind: ``place_activity``, the place layer's spike total in each map bin (the
    activity measure the chip gives; the matcher's gate is derived from it, see
    :func:`lensd.matching.activity_gate`). The STDP kind also gets each place neuron's mean
    and spread (its own gain and noise); template places share one gain, so they need none.
    """
    if m.kind == "stdp":
        m.calibration[prefix + "place_mean"] = r.mean(axis=0).astype(np.float32)
        m.calibration[prefix + "place_std"] = np.maximum(r.std(axis=0), 1e-3).astype(np.float32)
    if len(r) == r.shape[1]:  # one bin per place: the traverse the map was made from
        m.calibration[prefix + "place_activity"] = r.sum(axis=1).astype(np.float32)


def calibrate_events(m: PlaceMap, t: np.ndarray, idx: np.ndarray, n_bins: int, bin_us: int = 1_000_000) -> np.ndarray:
    """Calibrate the chip numerics on the mapping traverse's own input events.

    For a map made from an event recording this is what the device will see: the same
    software Speck dynamics on the same event timing (bursts as the camera passes an edge
    drive integrate-and-fire neurons differently from counts spread evenly over the bin),
    so the calibration matches the daemon's counts exactly. Returns the counts (n_bins, P).
    """
    out = chipmod.run_events(m.chip, t, idx, n_bins, bin_us).astype(np.float64)
    store_calibration(m, out)
    return out


def scores(m: PlaceMap, resp: np.ndarray, numerics: str = "chip") -> np.ndarray:
    """Single-bin match scores from responses, with the map's calibration if present."""
    prefix = "" if numerics == "chip" else "float_"
    return matching.place_scores(resp, m.calibration.get(prefix + "place_mean"), m.calibration.get(prefix + "place_std"))


def make_map(
    reference_counts: np.ndarray,
    cfg: TrainConfig = TrainConfig(),
    *,
    preprocessing: Preprocessing | None = None,
    places: list[Place] | None = None,
    input_scale: float | None = None,
    sequence_length: int = 10,
    source: str = "lensd train",
    progress=None,
    model: str = "stdp",
) -> PlaceMap:
    """Train, quantise and calibrate a map from one count vector per place.

    ``model``: ``stdp`` (the paper's network, trained with ``cfg``) or ``template`` (the
    fixed feature chain with one-shot place templates, :mod:`lensd.models`; ``cfg`` unused).
    This function's default stays ``stdp`` (callers that hand a TrainConfig mean it); the
    product's default kind, :data:`lensd.models.DEFAULT_KIND`, is what ``lensd train`` and
    the demo maps pass.
    """
    c = np.asarray(reference_counts, dtype=np.float64)
    if model not in models.KINDS:
        raise ValueError(f"model must be one of {models.KINDS}, got {model!r}")
    t0 = time.perf_counter()
    if model == "template":
        net = models.train_template(c)
        chip = models.quantize_chain(net, c)
        t_train = time.perf_counter() - t0
        training = {"model": "template", **net.params, "train_seconds": round(t_train, 4), "places": c.shape[0]}
    else:
        net = train(c, cfg, input_scale, progress)
        t_train = time.perf_counter() - t0
        chip = chipmod.quantize(net, c)
        training = {**cfg.as_dict(), "train_seconds": round(t_train, 3), "places": c.shape[0]}
    n = c.shape[0]
    if preprocessing is None:
        side = int(round(np.sqrt(c.shape[1])))
        preprocessing = Preprocessing(sensor_size=(side, side), roi_origin=(0, 0), roi_cut=(side - 1, side - 1), stride=1, pixel=(0, 0))
    m = PlaceMap(
        network=net,
        chip=chip,
        preprocessing=preprocessing,
        places=places if places is not None else [Place(i) for i in range(n)],
        matching={"sequence_length": int(sequence_length), "min_spikes": 1,
                  **({"kind": "flexible"} if model == "template" else {})},
        training=training,
        source=source,
    )
    calibrate(m, c)
    return m


def sequence_scores(single: np.ndarray, length: int, matcher="online", activity=None) -> np.ndarray:
    """Sequence-matched scores for a whole (Q, R) single-bin score matrix.

    ``online``: the causal diagonal matcher, (Q, R), rows before L-1 warming up.
    ``offline``: the paper's valid-region identity-kernel convolution, (Q-L+1, R-L+1).
    ``flexible``: :class:`lensd.matching.FlexibleMatcher` without gate, (Q, R). Or a matcher
    object (:func:`lensd.matching.matcher_for_map`), fed ``activity`` (Q,) per bin.
    """
    if not isinstance(matcher, str):
        return matcher.score_matrix(single, activity)
    if matcher == "flexible":
        return matching.FlexibleMatcher(single.shape[1], length).score_matrix(single)
    if matcher == "online":
        return matching.OnlineMatcher(single.shape[1], length).score_matrix(single)
    if matcher == "offline":
        return matching.sequence_match(single, length)
    raise ValueError(f"matcher must be 'online' or 'offline', got {matcher!r}")


def evaluate_sequence(single: np.ndarray, truth: np.ndarray, length: int, matcher="online",
                      ns=None, activity=None):
    """Sequence-match a (Q, R) single-bin score matrix and evaluate it against ``truth``.

    Online (diagonal, flexible or a matcher object): the warm-up rows (the first L-1 queries) are left out, every reference kept.
    Offline: the valid region, queries and references from L-1 on. Returns
    ``(evaluation, sequence scores, the truth rows/columns they stand for)``.
    """
    from lensd import metrics

    seq = sequence_scores(single, length, matcher, activity)
    if matcher != "offline":
        seq, aligned = seq[length - 1 :], truth[length - 1 :]
    else:
        aligned = truth[length - 1 :, length - 1 :]
    ev = metrics.evaluate(seq, aligned) if ns is None else metrics.evaluate(seq, aligned, ns=ns)
    return ev, seq, aligned
