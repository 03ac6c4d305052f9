"""Glue of the numerical core: frames in, a map out; a map and frames in, scores out.

Everything here works on arrays; the command line, the benchmarks and the daemon call it.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from lensd.core import chip as chipmod
from lensd.core import experiences, matching, models, network
from lensd.core.network import TrainConfig, infer, train
from lensd.errors import DataError
from lensd.io.mapfile import Place, PlaceMap, Preprocessing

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
    :func:`lensd.core.matching.place_scores`); computed once here, from the reference data only,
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
    :func:`lensd.core.matching.activity_gate`). The STDP kind also gets each place neuron's mean
    and spread (its own gain and noise); template places share one gain, so they need none.
    """
    if m.kind == "stdp":
        m.calibration[prefix + "place_mean"] = r.mean(axis=0).astype(np.float32)
        m.calibration[prefix + "place_std"] = np.maximum(r.std(axis=0), 1e-3).astype(np.float32)
    if len(r) == r.shape[1]:  # one bin per place: the traverse the map was made from
        m.calibration[prefix + "place_activity"] = r.sum(axis=1).astype(np.float32)
    m.training["calibration_bins"] = int(len(r))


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
    """Single-bin match scores per place (Q, places) from responses per output neuron (Q,
    neurons), with the map's calibration if present; a place with several experiences
    scores its best one (:mod:`lensd.core.experiences`)."""
    prefix = "" if numerics == "chip" else "float_"
    off = m.calibration.get("place_offset")  # template maps with a level part: one offset per place
    if off is not None:
        resp = np.asarray(resp, dtype=np.float64) - np.asarray(off, dtype=np.float64)
    single = matching.place_scores(resp, m.calibration.get(prefix + "place_mean"), m.calibration.get(prefix + "place_std"))
    return experiences.merge(m, single)  # per place: the best of its experiences (a map without: as is)


def make_map(
    reference_counts: np.ndarray,
    cfg: TrainConfig = TrainConfig(),
    *,
    preprocessing: Preprocessing | None = None,
    places: list[Place] | None = None,
    input_scale: float | None = None,
    sequence_length: int = matching.DEFAULT_SEQUENCE_LENGTH,
    source: str = "lensd train",
    progress=None,
    model: str = "stdp",
    level: float | None = None,
) -> PlaceMap:
    """Train, quantise and calibrate a map from one count vector per place.

    ``model``: ``stdp`` (the paper's network, trained with ``cfg``) or ``template`` (the
    fixed feature chain with one-shot place templates, :mod:`lensd.core.models`; ``cfg`` unused).
    This function's default stays ``stdp`` (callers that hand a TrainConfig mean it); the
    product's default kind, :data:`lensd.core.models.DEFAULT_KIND`, is what ``lensd train`` and
    the demo maps pass.
    """
    c = np.asarray(reference_counts, dtype=np.float64)
    if model not in models.KINDS:
        raise ValueError(f"model must be one of {models.KINDS}, got {model!r}")
    t0 = time.perf_counter()
    offsets = None
    if model == "template":
        net = models.train_template(c, level=level)
        chip = models.quantize_chain(net, c)
        offsets = models.place_offsets(net, c)
        t_train = time.perf_counter() - t0
        if progress:  # one shot: the templates are made all at once
            progress(1, 1, "templates")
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
                  **({"kind": "paced"} if model == "template" else {})},
        training=training,
        source=source,
    )
    calibrate(m, c)
    if model == "template" and offsets is not None:
        m.calibration["place_offset"] = offsets.astype(np.float32)
    return m


def sequence_scores(single: np.ndarray, length: int, matcher="online", activity=None) -> np.ndarray:
    """Sequence-matched scores for a whole (Q, R) single-bin score matrix.

    ``online``: the causal diagonal matcher, (Q, R), rows before L-1 warming up.
    ``offline``: the paper's valid-region identity-kernel convolution, (Q-L+1, R-L+1).
    ``flexible``: :class:`lensd.core.matching.FlexibleMatcher` without gate, (Q, R). Or a matcher
    object (:func:`lensd.core.matching.matcher_for_map`), fed ``activity`` (Q,) per bin.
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
                      ns=None, activity=None, hard: np.ndarray | None = None):
    """Sequence-match a (Q, R) single-bin score matrix and evaluate it against ``truth``.

    Online (diagonal, flexible or a matcher object): the warm-up rows (the first L-1 queries) are left out, every reference kept.
    Offline: the valid region, queries and references from L-1 on. ``hard``: the paper's
    convention (``truth`` is then the soft ground truth, see :func:`lensd.core.metrics.paper_scores`).
    Returns ``(evaluation, sequence scores, the truth rows/columns they stand for)``.
    """
    from lensd.core import metrics

    seq = sequence_scores(single, length, matcher, activity)
    cut = (slice(length - 1, None),) if matcher != "offline" else (slice(length - 1, None), slice(length - 1, None))
    if matcher != "offline":
        seq = seq[length - 1 :]
    aligned = truth[cut]
    h = None if hard is None else np.asarray(hard)[cut]
    kw = {} if ns is None else {"ns": ns}
    ev = metrics.evaluate(seq, aligned, hard=h, **kw)
    return ev, seq, aligned


def online_matches(single: np.ndarray, length: int, top_k: int = 5, matcher=None, activity=None) -> list:
    """An online matcher's answer (:class:`lensd.core.matching.Match`) for every query row: the
    diagonal one, or ``matcher`` (e.g. :func:`lensd.core.matching.matcher_for_map`) fed
    ``activity`` (Q,) per bin as the daemon feeds it."""
    if matcher is None:
        matcher = matching.OnlineMatcher(single.shape[1], length, top_k=top_k)
        return [matcher.push(row) for row in np.asarray(single)]
    matcher.reset()
    act = [None] * len(single) if activity is None else activity
    return [matcher.push(row, a) for row, a in zip(np.asarray(single), act)]


def along_route_errors(route, places: np.ndarray, coords: np.ndarray, truth: np.ndarray):
    """Per-query error to the nearest true reference place: (places, route units), NaN where
    the estimate is missing (NaN) or the query has no truth. On a loop, distances wrap."""
    n = route.n_places
    idx = np.arange(n)
    e_p = np.full(len(places), np.nan)
    e_u = np.full(len(places), np.nan)
    for q, (p, s) in enumerate(zip(places, coords)):
        true = idx[np.asarray(truth[q]) > 0]
        if not len(true) or not np.isfinite(p):
            continue
        dp = np.abs(true - p)
        du = np.abs(route.s[true] - s)
        if route.loop:
            dp = np.minimum(dp, n - dp)
            du = np.minimum(du, route.length - du)
        e_p[q], e_u[q] = dp.min(), du.min()
    return e_p, e_u


def evaluate_track(m: PlaceMap, single: np.ndarray, spikes: np.ndarray, gt: np.ndarray, length: int, *,
                   tolerance: int = 3, settings=None, kalman_factory=None, bin_s: float = 1.0,
                   min_spikes: int = 1, top_k: int = 5, noise_model=None, matcher=None, activity=None) -> dict:
    """Recall@1 and along-route error with and without the pose track, over the queries
    after the matcher's warm-up (as :func:`evaluate_sequence` online).

    What a robot reading ``lensd.pose/1`` gets: the track's place (rounded) while tracking,
    and the bin's own place estimate (the message's ``measurement.place``) while the track is
    lost or initialising — so ``track.recall_at_1`` and ``track.error_places`` are over the
    same queries as the raw matcher's. ``lost_fraction``: the queries without a track
    (lost or initialising). ``tracked``: the figures over the tracked queries only, beside
    the raw matcher's on those same queries, and how often the true place lies within 2
    sigma of the track (is the reported uncertainty honest?). ``strict_recall_at_1``: a
    query without a track counts as wrong. Errors: to the nearest true reference place, in
    places, and in metres where the map has positions.
    """
    from lensd.core import track

    route = track.Route.from_map(m)
    matches = online_matches(single, length, top_k, matcher, activity)
    run = track.run_sequence(route, matches, spikes, bin_s=bin_s, settings=settings or track.TrackSettings(),
                             kalman_factory=kalman_factory, min_spikes=min_spikes,
                             **({} if noise_model is None else {"noise_model": noise_model}))
    keep = slice(length - 1, None)
    g = np.asarray(gt)[keep]
    has = (g > 0).any(axis=1)
    raw_p = np.array([float(mt.place) if n >= min_spikes else np.nan for mt, n in zip(matches, spikes)])[keep]
    tracking = run.tracking[keep]
    trk_p = np.where(tracking, np.round(run.places[keep]), raw_p)  # the track, else the bin's estimate

    def coord(p):
        return np.array([route.s[int(x)] if np.isfinite(x) else np.nan for x in p])

    e_raw_p, e_raw_u = along_route_errors(route, raw_p, coord(raw_p), g)
    trk_s = np.where(tracking, run.coords[keep], coord(raw_p))
    e_trk_p, e_trk_u = along_route_errors(route, trk_p, trk_s, g)
    _, e_cont = along_route_errors(route, run.places[keep], run.coords[keep], g)  # unrounded, route units
    sig = run.sigmas[keep]

    def stats(e):
        e = e[np.isfinite(e)]
        return {"mean": round(float(e.mean()), 3), "p95": round(float(np.percentile(e, 95)), 3)} if len(e) else {"mean": None, "p95": None}

    def recall(e, where):
        w = where & has
        return round(float(np.mean(np.nan_to_num(e[w], nan=np.inf) <= tolerance)), 4) if w.any() else None

    on = tracking & has
    everywhere = np.ones_like(has)
    out = {
        "raw": {"recall_at_1": recall(e_raw_p, everywhere), "error_places": stats(e_raw_p)},
        "track": {
            "recall_at_1": recall(e_trk_p, everywhere),
            "error_places": stats(e_trk_p),
            "lost_fraction": round(float(np.mean(~tracking[has])), 4) if has.any() else 1.0,
            "strict_recall_at_1": recall(np.where(tracking, e_trk_p, np.nan), everywhere),
            "tracked": {
                "queries": int(on.sum()),
                "recall_at_1": recall(e_trk_p, tracking),
                "error_places": stats(np.where(on, e_trk_p, np.nan)),
                "raw_recall_at_1": recall(e_raw_p, tracking),
                "raw_error_places": stats(np.where(on, e_raw_p, np.nan)),
                "within_2_sigma": round(float(np.mean(e_cont[on] <= 2 * sig[on])), 4) if on.any() else None,
            },
            "units": route.units,
        },
    }
    if route.units == "m":
        out["raw"]["error_m"] = stats(e_raw_u)
        out["track"]["error_m"] = stats(e_trk_u)
        out["track"]["tracked"]["error_m"] = stats(np.where(on, e_trk_u, np.nan))
        out["track"]["tracked"]["raw_error_m"] = stats(np.where(on, e_raw_u, np.nan))
    return out

# --- extending a map with new places ----------------------------------------------------------

class ExtendError(DataError):
    """A map cannot be extended as asked (does not fit, wrong input size, unknown kind)."""


def max_places(inputs: int, features: int, preprocessing=None, upper: int = 1 << 16, fits=None) -> int:
    """The most place neurons a network with this input and feature layer can have on
    Speck2f (0 if none): the fit check is monotone in places, so a bisection finds it.
    ``fits(places) -> bool`` replaces the two-layer LENS check (e.g. :func:`chain_fits`)."""
    if fits is None:
        fits = lambda p: chipmod.check_network_fit(inputs, features, p, preprocessing).fits  # noqa: E731
    if not fits(1):
        return 0
    lo, hi = 1, 2
    while hi <= upper and fits(hi):
        lo, hi = hi, hi * 2
    hi = min(hi, upper + 1)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return lo


def place_fit(m: PlaceMap, places: int):
    """The fit report of ``m``'s network with its place layer grown (or shrunk) to
    ``places`` neurons, every other layer as it is: the LENS two-layer check for the paper's
    kind, the chain's own layers (:func:`lensd.core.chip.chain_layer_specs`) for a chain kind."""
    if not isinstance(m.network, models.ChainNetwork):
        n_inputs, n_feat, _ = m.shape
        return chipmod.check_network_fit(n_inputs, n_feat, places, m.preprocessing)
    specs = chipmod.chain_layer_specs(m.chip, m.preprocessing)
    specs[-1] = dataclasses.replace(specs[-1], f=int(places))
    return chipmod.check_fit(specs)


def map_kind(m: PlaceMap) -> str:
    """The kind of network a map holds ("stdp": LENS's STDP features + delta-rule places).
    Other kinds register an extender in :data:`EXTENDERS` under their name."""
    return str(getattr(m, "kind", None) or m.training.get("kind") or "stdp")


def _pooled(mean0: np.ndarray, std0: np.ndarray, n0: int, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and spread over n0 earlier bins (given by their mean/std) plus the rows of r."""
    n1 = len(r)
    m0, s0 = mean0.astype(np.float64), std0.astype(np.float64)
    mean = (n0 * m0 + r.sum(axis=0)) / (n0 + n1)
    var = (n0 * (s0 ** 2 + m0 ** 2) + (r ** 2).sum(axis=0)) / (n0 + n1) - mean ** 2
    return mean, np.sqrt(np.maximum(var, 0.0))


def _extend_stdp(m: PlaceMap, new_counts: np.ndarray, places: list[Place], calibration, earlier, progress):
    c = np.asarray(new_counts, dtype=np.float64)
    _, n_feat, n_old = m.shape
    n_new = len(c)
    kept = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in m.training.items() if k in kept})
    cfg = dataclasses.replace(cfg, features=n_feat, seed=int(cfg.seed) + n_old)
    net = m.network
    x = c * net.input_scale
    f = network.feature_response(net.w_feat.astype(np.float64), x)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    w_new, thr_new = network.train_output_layer(f, cfg, rng, network._rates(cfg.rate_feat, n_feat), progress)
    t_train = time.perf_counter() - t0
    # the chip's place layer keeps its weight step and its one threshold: the old rows stay
    # bit-identical and the new ones are quantised on the same scale
    ch = m.chip
    q = np.rint(w_new / ch.scale_out)
    clipped = int(np.count_nonzero(np.abs(q) > 127))
    q_new = np.clip(q, *chipmod.INT8).astype(np.int8)
    thr_val = int(np.median(ch.thr_out)) if len(ch.thr_out) else 1
    new_net = network.LensNetwork(
        w_feat=net.w_feat, w_out=np.vstack([net.w_out, w_new.astype(np.float32)]),
        thr_feat=net.thr_feat, thr_out=np.concatenate([net.thr_out, thr_new.astype(np.float32)]),
        input_scale=net.input_scale)
    new_chip = dataclasses.replace(
        ch, w_out=np.vstack([ch.w_out, q_new]),
        thr_out=np.concatenate([ch.thr_out, np.full(n_new, thr_val, dtype=ch.thr_out.dtype)]))
    n_cal = int(m.training.get("calibration_bins") or m.training.get("places") or n_old)
    out = PlaceMap(
        network=new_net, chip=new_chip, preprocessing=m.preprocessing, places=list(m.places) + list(places),
        matching=dict(m.matching), calibration={},
        training={**m.training, "places": n_old + n_new,
                  "extended": list(m.training.get("extended", []))[-31:] + [
                      {"from_map": m.map_id, "old_places": n_old, "new_places": n_new,
                       "train_seconds": round(t_train, 3), "clipped_weights": clipped}]},
        source=m.source)
    window = m.sequence_length
    n_cal_new = n_new
    old = None
    if earlier is not None:
        # the new place neurons alone on the earlier traverse(s): the layers are feed-forward
        # and place neurons independent, so this is exactly their part of the whole network
        only_new = PlaceMap(network=dataclasses.replace(new_net, w_out=new_net.w_out[n_old:], thr_out=new_net.thr_out[n_old:]),
                            chip=dataclasses.replace(new_chip, w_out=new_chip.w_out[n_old:], thr_out=new_chip.thr_out[n_old:]),
                            preprocessing=m.preprocessing, places=list(places))
        old = earlier(only_new)
    for numerics, prefix in (("chip", ""), ("float", "float_")):
        mean0, std0 = m.calibration.get(prefix + "place_mean"), m.calibration.get(prefix + "place_std")
        if mean0 is None or std0 is None:
            continue
        if numerics == "chip" and calibration is not None:
            r, bin_places = calibration(out)
            r = np.asarray(r, dtype=np.float64)
            n_cal_new = len(r)
        else:
            r, bin_places = responses(out, c, numerics), np.arange(n_new)
        if old is not None:  # the earlier traverse itself: exact statistics for the new places too
            prior = np.asarray(old[numerics], dtype=np.float64)
            mu_old, sd_old = _pooled(mean0, std0, n_cal, r[:, :n_old])
            both = np.vstack([prior, r[:, n_old:]])
            mu, sd = np.concatenate([mu_old, both.mean(axis=0)]), np.concatenate([sd_old, both.std(axis=0)])
        else:
            mu, sd = extended_calibration(mean0, std0, n_cal, r, n_old, np.asarray(bin_places), window)
        out.calibration[prefix + "place_mean"] = mu.astype(np.float32)
        out.calibration[prefix + "place_std"] = np.maximum(sd, 1e-3).astype(np.float32)
        act0 = m.calibration.get(prefix + "place_activity")
        if act0 is not None:  # the place layer's spike total per map bin (flexible matcher's gate)
            one_per_place = numerics == "float" or calibration is None  # r is then one row per new place
            per_place = r if one_per_place else responses(out, c, numerics)
            # old bins: their stored totals, scaled by what the new neurons add on the new drive
            grow = float(r.sum() / max(r[:, :n_old].sum(), 1e-9))
            out.calibration[prefix + "place_activity"] = np.concatenate(
                [np.asarray(act0, dtype=np.float64) * grow, per_place.sum(axis=1)]).astype(np.float32)
    out.training["calibration_bins"] = n_cal + n_cal_new
    return out


def extended_calibration(mean0: np.ndarray, std0: np.ndarray, n0: int, r: np.ndarray, n_old: int,
                         bin_places: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Place response statistics of an extended map over the old and the new traverse.

    Old places pool their stored statistics (``n0`` bins of the earlier traverse) with their
    responses ``r[:, :n_old]`` on the new one: exact. A new place was never shown the earlier
    traverse; its responses there are estimated by its responses on the new traverse's bins
    *away from* itself (``bin_places``: the new place each bin lies in, -1 for none; away =
    more than ``window`` places, the matcher's sequence length), which is what the earlier
    traverse is to it: other places. Without that, its statistics come from a stretch where
    it is itself a good part of the time, and it loses to the old places everywhere.
    """
    mu_old, sd_old = _pooled(mean0, std0, n0, r[:, :n_old])
    new = r[:, n_old:]
    j = np.arange(new.shape[1])
    far = (bin_places[:, None] < 0) | (np.abs(bin_places[:, None] - j[None, :]) > window)
    enough = far.sum(axis=0) >= 2
    far = np.where(enough[None, :], far, True)  # too short to tell: all bins
    k = far.sum(axis=0)
    bg_mu = (new * far).sum(axis=0) / k
    bg_sd = np.sqrt(np.maximum((new ** 2 * far).sum(axis=0) / k - bg_mu ** 2, 0.0))
    mu_new, sd_new = _pooled(bg_mu, bg_sd, n0, new)
    return np.concatenate([mu_old, mu_new]), np.concatenate([sd_old, sd_new])


#: calibration arrays with one entry per output neuron (sliced with the neurons); the
#: ``place_activity`` ones are per map bin and are the caller's to recompute
PER_NEURON_CALIBRATION = ("place_mean", "place_std", "float_place_mean", "float_place_std", "place_offset")


def place_subset(m: PlaceMap, neurons, places: list[Place] | None = None) -> PlaceMap:
    """A map holding only the place neurons ``neurons`` (a slice or index array) of ``m``:
    every other layer as it is, the place layer's rows of those neurons. The place layer's
    neurons are independent and the network feed-forward, so their responses are exactly
    their part of the whole map's. The per-neuron calibration (:data:`PER_NEURON_CALIBRATION`)
    goes with them; matching, training and source are ``m``'s."""
    net, ch = m.network, m.chip
    if isinstance(net, models.ChainNetwork):
        fl = net.layers[-1]
        net2 = models.ChainNetwork(net.kind, list(net.layers[:-1]) + [models.FloatLayer(fl.name, fl.w[neurons], fl.thr[neurons])],
                                   net.input_scale, dict(net.params))
        cl = ch.layers[-1]
        ch2 = chipmod.ChipNetwork.from_layers(list(ch.layers[:-1]) + [dataclasses.replace(cl, w=cl.w[neurons], thr=cl.thr[neurons])])
    else:
        net2 = dataclasses.replace(net, w_out=net.w_out[neurons], thr_out=net.thr_out[neurons])
        ch2 = dataclasses.replace(ch, w_out=ch.w_out[neurons], thr_out=ch.thr_out[neurons])
    n = m.shape[2]
    cal = {k: np.asarray(v)[neurons] for k, v in m.calibration.items()
           if k in PER_NEURON_CALIBRATION and np.ndim(v) == 1 and len(v) == n}
    return PlaceMap(network=net2, chip=ch2, preprocessing=m.preprocessing,
                    places=list(places) if places is not None else [m.places[i] for i in np.arange(n)[neurons]],
                    matching=dict(m.matching), calibration=cal, training=dict(m.training), source=m.source)


def _only_places(m: PlaceMap, lo: int, places: list[Place]) -> PlaceMap:
    """A map holding only place neurons ``lo:`` of ``m`` (:func:`place_subset`)."""
    return place_subset(m, slice(lo, None), places)


def _extend_template(m: PlaceMap, new_counts: np.ndarray, places: list[Place], calibration, earlier, progress):
    """Template maps: each new place's template appended (:func:`lensd.core.models.extend_places`:
    the map's feature layers and compression strength, the place layer's weight scale and
    threshold), the old rows untouched. Template places need no per-neuron statistics;
    what is recalibrated is ``place_activity``, the place layer's total in each map bin (the
    flexible matcher's gate, :func:`lensd.core.matching.activity_gate`), which the new neurons
    raise everywhere: on the new bins it is measured (the device's own bins via
    ``calibration`` where they are one per place, else the frame path), on the old bins the
    new neurons' responses over the earlier traverse are added where it is at hand
    (``earlier``: exact), else the old totals are scaled by how much the new neurons add on
    the new drive's bins (estimated)."""
    c = np.asarray(new_counts, dtype=np.float64)
    _, _, n_old = m.shape
    n_new = len(c)
    t0 = time.perf_counter()
    net, chip = models.extend_places(m.network, m.chip, c)
    t_train = time.perf_counter() - t0
    if progress is not None:
        progress(1, 1, "place")
    last = chip.layers[-1]
    w_new = np.asarray(net.layers[-1].w[n_old:], np.float64)
    clipped = int(np.count_nonzero(np.abs(np.rint(w_new / last.scale)) > 127))
    out = PlaceMap(
        network=net, chip=chip, preprocessing=m.preprocessing, places=list(m.places) + list(places),
        matching=dict(m.matching), calibration={},
        training={**m.training, "places": n_old + n_new,
                  "extended": list(m.training.get("extended", []))[-31:] + [
                      {"from_map": m.map_id, "old_places": n_old, "new_places": n_new,
                       "train_seconds": round(t_train, 4), "clipped_weights": clipped}]},
        source=m.source)
    old = earlier(_only_places(out, n_old, places)) if earlier is not None else None
    n_cal = int(m.training.get("calibration_bins") or n_old)
    exact = False
    for numerics, prefix in (("chip", ""), ("float", "float_")):
        act0 = m.calibration.get(prefix + "place_activity")
        if act0 is None or len(act0) != n_old:
            continue
        r = None
        if numerics == "chip" and calibration is not None:
            r = np.asarray(calibration(out)[0], dtype=np.float64)
            if len(r) != n_new:  # the device's bins are not the places (distance places)
                r = None
        if r is None:
            r = responses(out, c, numerics)  # one row per new place
        if old is not None and len(old[numerics]) == n_old:  # the earlier traverse, one bin per old place
            add = np.asarray(old[numerics], dtype=np.float64).sum(axis=1)
            act_old = np.asarray(act0, dtype=np.float64) + add
            exact = True
        else:
            grow = float(r.sum() / max(r[:, :n_old].sum(), 1e-9))
            act_old = np.asarray(act0, dtype=np.float64) * grow
        out.calibration[prefix + "place_activity"] = np.concatenate([act_old, r.sum(axis=1)]).astype(np.float32)
    off0 = m.calibration.get("place_offset")
    if off0 is not None and len(off0) == n_old:  # the level part's host-side offsets: the new places' own
        new_off = models.place_offsets(net, c)
        if new_off is not None:
            out.calibration["place_offset"] = np.concatenate([np.asarray(off0, np.float64), new_off]).astype(np.float32)
    out.training["calibration_bins"] = n_cal + n_new
    out.training["extended"][-1]["old_activity"] = "measured" if exact else "estimated"
    return out


def old_rows_unchanged(old: PlaceMap, new: PlaceMap) -> bool:
    """Whether every layer of ``new`` (chip integers and float weights) starts with ``old``'s
    rows bit for bit: what extending promises the old places."""
    def same(a, b):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape[1:] == b.shape[1:] and np.array_equal(b[: len(a)], a)

    if len(old.chip.layers) != len(new.chip.layers):
        return False
    for a, b in zip(old.chip.layers, new.chip.layers):
        if not (same(a.w, b.w) and same(a.thr, b.thr) and a.scale == b.scale and a.vmin == b.vmin and a.leak == b.leak):
            return False
    if isinstance(old.network, models.ChainNetwork):
        if not isinstance(new.network, models.ChainNetwork) or new.network.params != old.network.params:
            return False
        pairs = [(a.w, b.w) for a, b in zip(old.network.layers, new.network.layers)] + \
                [(a.thr, b.thr) for a, b in zip(old.network.layers, new.network.layers)]
    else:
        pairs = [(old.network.w_feat, new.network.w_feat), (old.network.w_out, new.network.w_out),
                 (old.network.thr_feat, new.network.thr_feat), (old.network.thr_out, new.network.thr_out)]
    return all(same(a, b) for a, b in pairs)


#: map kind -> extender(map, new_counts, places, calibration, earlier, progress) -> new map
EXTENDERS = {"stdp": _extend_stdp, "template": _extend_template}


def extend_map(m: PlaceMap, new_counts: np.ndarray, *, places: list[Place] | None = None,
               calibration=None, earlier=None, progress=None, check_fit: bool = True) -> PlaceMap:
    """A new map: ``m``'s places (their weights bit-identical) followed by one new place per
    row of ``new_counts`` (event counts per input per bin, as the map's front end makes
    them). Only the new places' output neurons are trained; the feature layer, the chip's
    weight scale and threshold stay. Refuses with :class:`ExtendError` (saying how many
    places would fit) when the result does not fit on Speck2f (the map's own chain:
    :func:`place_fit`). ``stdp`` maps train the new place neurons by the delta rule on the
    kept feature layer; ``template`` maps append the new places' templates
    (:func:`_extend_template`); the result is of the map's kind.

    ``calibration(new_map)`` may return the new map's chip responses (bins, P) on the new
    traverse as the device sees it (e.g. :func:`lensd.core.chip.run_events` on its input events)
    and the new place each bin lies in (-1: none); otherwise the frame path on
    ``new_counts`` is used, one bin per new place (see :func:`extended_calibration`).
    ``earlier(net)``, where the earlier traverse(s) the map was made from are at hand,
    returns the responses of ``net`` (a map holding only the new place neurons) there,
    ``{"chip": (bins, new), "float": (bins, new)}``: then the new places are calibrated
    exactly on the old and the new traverse together (the old ones always are, from their
    stored statistics), instead of estimating their statistics over the old one. Only the
    new neurons run over the earlier traverse, so this costs a fraction of a calibration
    of the whole map. ``check_fit=False``: no fit check (a map to be cut into atlas segments,
    each checked then, :func:`place_subset`). Dispatches on
    :func:`map_kind` through :data:`EXTENDERS`.
    """
    c = np.asarray(new_counts, dtype=np.float64)
    n_inputs, n_feat, n_old = m.shape
    if c.ndim != 2 or c.shape[1] != n_inputs:
        raise ExtendError(f"new places need counts of shape (places, {n_inputs}), got {c.shape}")
    if len(c) < 1:
        raise ExtendError("no new places to add")
    if not np.isfinite(c).all() or (c < 0).any():
        raise ExtendError("new counts must be finite and non-negative")
    total = n_old + len(c)
    if check_fit and not place_fit(m, total).fits:
        most = max_places(n_inputs, n_feat, m.preprocessing, fits=lambda p: place_fit(m, p).fits)
        feat = f"{n_feat} features" if map_kind(m) == "stdp" else f"this {map_kind(m)} map's {n_feat}-input place layer"
        raise ExtendError(
            f"{n_old} + {len(c)} = {total} places do not fit on Speck2f with {feat}: at most {most} "
            f"places fit ({max(most - n_old, 0)} new); add fewer places (e.g. a larger place spacing) or retrain")
    kind = map_kind(m)
    ext = EXTENDERS.get(kind)
    if ext is None:
        raise ExtendError(f"maps of kind {kind!r} cannot be extended (know {', '.join(sorted(EXTENDERS))})")
    if places is None:
        places = [Place(n_old + i) for i in range(len(c))]
    if len(places) != len(c):
        raise ExtendError(f"{len(places)} places given for {len(c)} new count rows")
    places = [Place(n_old + i, p.name, p.position) for i, p in enumerate(places)]
    return ext(m, c, places, calibration, earlier, progress)
