"""Map kinds beside the paper's STDP network: fixed, chip-computable feature chains with
one-shot place templates.

``stdp`` is the paper's model (:mod:`lensd.core.network`: STDP features, delta-rule places).
``template`` is a three-layer chain the Speck2f computes with plain integrate-and-fire
neurons and no bias:

1. ``knee`` (4N neurons for N inputs): per input pixel an identity neuron (weight e_i) and
   three "knee" neurons with weights e_i - c/N for c = 0.5, 1, 2, so each fires about
   max(x_i - c * mean(x), 0): how far the pixel stands above c times the frame mean.
2. ``compress`` (N neurons): g_i = max(f_id - s (0.4 f_k1 + 0.3 f_k2 + 0.2 f_k3), 0), a
   piecewise-linear, log-like compression of each pixel relative to the frame mean: bright
   pixels stop dominating a frame. ``s`` (0..1) is the compression strength, derived from
   the map traverse (:func:`compression_strength`), not a constant.
3. ``place`` (one neuron per place): the place's z-scored compressed frame as its weights,
   learnt in one shot (the fixed point of Oja's rule for one sample). Its drive is the
   Pearson correlation of the place's frame with the current one, times a per-bin factor
   common to all places, which the row z-scoring of the matcher removes. Where the map's
   frames are flat (compression strength below 1), each place's weights also carry
   ``2 * level_scale * r`` (r: its compressed features) and the host subtracts
   ``level_scale * ||r||^2`` per place (calibration ``place_offset``): a level-keeping
   Euclidean part beside the correlation, weighted from the map traverse
   (:func:`level_weight`), because there the absolute counts carry information.

Why: on Brisbane the STDP features are the ceiling (no STDP variant passed 0.44 at L = 4),
and delta-rule place neurons carry each their own gain and noise; templates on features
that keep what the pixels carry beat SAD there. Why the strength is derived: on the
synthetic route (dense, flat frames) the compression costs single-bin recall, on Brisbane
(sparse, peaky frames) it is what makes the features work.

Training is a few array operations (milliseconds); a place is added by appending one row
(:func:`extend_places`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lensd.core import chip as chipmod

KINDS = ("stdp", "template")
DEFAULT_KIND = "template"  # the paper's stdp stays selectable (`lensd train --model stdp`)
KNEE_CS = (0.5, 1.0, 2.0)
KNEE_WEIGHTS = (0.4, 0.3, 0.2)


@dataclass(frozen=True)
class FloatLayer:
    """One dense float layer: weights (out, in) and per-neuron thresholds (out,)."""

    name: str
    w: np.ndarray
    thr: np.ndarray


@dataclass
class ChainNetwork:
    """A chain of dense float layers, rate model ``x_l = max(W_l x_{l-1}, 0) / thr_l``.

    The float counterpart of a :class:`lensd.core.chip.ChipNetwork` built with ``from_layers``:
    quantisation (:func:`quantize_chain`) sets ``thr_l`` to the chip threshold in float
    units, so the float rates are what the chip's integer counts approximate.
    ``input_scale`` is kept for symmetry with :class:`lensd.core.network.LensNetwork` (inputs are
    event counts; 1.0). ``params`` records how the kind built it (compression strength, ...).
    """

    kind: str
    layers: list[FloatLayer]
    input_scale: float = 1.0
    params: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(inputs, inputs of the place layer, places)."""
        return (int(self.layers[0].w.shape[1]), int(self.layers[-1].w.shape[1]), int(self.layers[-1].w.shape[0]))

    # the two-layer names some callers read; for a chain, first and last layer
    @property
    def w_feat(self) -> np.ndarray:
        return self.layers[0].w

    @property
    def w_out(self) -> np.ndarray:
        return self.layers[-1].w


def infer_chain(net: ChainNetwork, counts: np.ndarray) -> np.ndarray:
    """Float rates of the place layer (N, P) for event counts (N, I)."""
    x = np.asarray(counts, dtype=np.float64) * float(net.input_scale)
    for l in net.layers:
        x = np.maximum(x @ np.asarray(l.w, np.float64).T, 0.0) / np.asarray(l.thr, np.float64)
    return x


# ----- the template kind ------------------------------------------------------------------------


def frame_peakiness(counts: np.ndarray) -> float:
    """Median over the traverse of (frame median / frame mean): how peaky its frames are.

    An exponential distribution of pixel values gives ln 2 = 0.69; sparse frames with a few
    bright pixels (Brisbane: 0.16-0.30) give less, dense flat frames (the synthetic street:
    0.70-0.86) more. Frames with no events are left out.
    """
    c = np.asarray(counts, dtype=np.float64)
    mean = c.mean(axis=1)
    ok = mean > 0
    if not ok.any():
        return math.log(2.0)
    return float(np.median(np.median(c[ok], axis=1) / mean[ok]))


def compression_strength(counts: np.ndarray) -> float:
    """The compression strength ``s`` for a map traverse: 1 for frames twice as peaky as an
    exponential distribution (peakiness <= ln2 / 2) or more, 0 for frames no peakier than one
    (>= ln 2), linear between. Why these reference points: ln 2 is where the brightest few
    pixels stop carrying most of a frame's mass; the compression is only worth its loss of
    contrast where they do."""
    rho = frame_peakiness(counts)
    ln2 = math.log(2.0)
    return float(np.clip((ln2 - rho) / (ln2 / 2.0), 0.0, 1.0))


def knee_weights(n: int) -> np.ndarray:
    """(4N, N): identity rows, then the three knee blocks e_i - c/N."""
    eye = np.eye(n)
    return np.concatenate([eye] + [eye - c / n for c in KNEE_CS]).astype(np.float64)


def compress_weights(n: int, strength: float) -> np.ndarray:
    """(N, 4N): g_i = f_id,i - s * sum_k a_k f_k,i."""
    eye = np.eye(n)
    return np.concatenate([eye] + [-strength * a * eye for a in KNEE_WEIGHTS], axis=1)


def _zrows(x: np.ndarray) -> np.ndarray:
    mu = x.mean(axis=1, keepdims=True)
    sd = x.std(axis=1, keepdims=True)
    return np.divide(x - mu, sd, out=np.zeros_like(x), where=sd > 1e-12)


def features(net_or_strength, counts: np.ndarray) -> np.ndarray:
    """The compressed features g (N, I) of event counts in float (before the place layer)."""
    s = net_or_strength.params["strength"] if isinstance(net_or_strength, ChainNetwork) else float(net_or_strength)
    x = np.asarray(counts, dtype=np.float64)
    k = np.maximum(x @ knee_weights(x.shape[1]).T, 0.0)
    return np.maximum(k @ compress_weights(x.shape[1], s).T, 0.0)


def templates(g: np.ndarray) -> np.ndarray:
    """One-shot place weights: each place's z-scored feature vector (rows)."""
    return _zrows(np.asarray(g, dtype=np.float64))


def level_share(g: np.ndarray) -> float:
    """The share of the map traverse's between-place feature variance that lies in the
    frames' mean level (N x the variance of the row means over the summed per-feature
    variances; 0..1): how much telling places apart by their level can add to telling them
    apart by their shape."""
    g = np.asarray(g, dtype=np.float64)
    tot = float(g.var(axis=0).sum())
    return float(np.clip(g.shape[1] * g.mean(axis=1).var() / tot, 0.0, 1.0)) if tot > 1e-12 else 0.0


def level_weight(strength: float, g: np.ndarray) -> float:
    """How much of the absolute level the place scores keep, relative to the z-scored
    correlation: ``(1 - s) * level_share(g)`` for compression strength ``s`` and the map's
    features ``g``. Why ``1 - s``: frames no peakier than an exponential distribution
    (s = 0: dense and flat, each pixel a count of its own) carry information in absolute
    counts, which the z-scored templates remove; peaky frames (s = 1) carry it in where the
    bright pixels are, and there the level is what changes between traverses (light,
    exposure), so it is left out. Why the level share: it is what the level adds."""
    return float(np.clip(1.0 - float(strength), 0.0, 1.0)) * level_share(g)


def place_rows(g: np.ndarray, level_scale: float) -> np.ndarray:
    """Place-layer weights for feature rows ``g``: the z-scored template plus
    ``2 * level_scale * g``, the linear part of ``-level_scale * ||q - g||^2`` (its
    ``||g||^2`` part is a host-side per-place offset, :func:`place_offsets`)."""
    g = np.asarray(g, dtype=np.float64)
    return templates(g) + 2.0 * float(level_scale) * g


def _level_scale(g: np.ndarray, beta: float) -> float:
    """The factor that gives the Euclidean part ``beta`` times the z-scored part's spread
    across places, measured on the map traverse's own features (the traverse as its own
    query): a map-derived unit, not a constant."""
    if beta <= 0:
        return 0.0
    a = np.maximum(g @ templates(g).T, 0.0)
    b = 2.0 * g @ g.T - (g * g).sum(axis=1)[None, :]
    sa, sb = float(np.median(a.std(axis=1))), float(np.median(b.std(axis=1)))
    return float(beta * sa / sb) if sb > 1e-12 else 0.0


def place_offsets(net: ChainNetwork, counts: np.ndarray) -> np.ndarray | None:
    """Per-place score offsets (host side, subtracted from the place-layer counts before
    the row z-scoring) for places made from ``counts``: ``level_scale * ||g||^2`` in the
    place layer's count units (the float thresholds of every layer, which
    :func:`quantize_chain` sets to the chip's). None for maps without a level part."""
    lam = float(net.params.get("level_scale", 0.0))
    if lam <= 0:
        return None
    g = features(net, counts)
    units = float(np.prod([float(l.thr[0]) for l in net.layers]))
    return (lam * (g * g).sum(axis=1) / units).astype(np.float64)


def train_template(counts: np.ndarray, strength: float | None = None, level: float | None = None) -> ChainNetwork:
    """The float template chain for a map traverse's counts (N places, I inputs).

    ``level`` (default :func:`level_weight` of the strength): the weight of a
    level-keeping Euclidean score beside the z-scored correlation, relative to its spread.
    Thresholds are 1 here (rates in drive units); :func:`quantize_chain` replaces them by
    the chip's, in float units.
    """
    c = np.asarray(counts, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] < 2:
        raise ValueError(f"expected counts (places, inputs >= 2), got shape {c.shape}")
    s = compression_strength(c) if strength is None else float(strength)
    n = c.shape[1]
    w1, w2 = knee_weights(n), compress_weights(n, s)
    g = features(s, c)
    beta = level_weight(s, g) if level is None else float(level)
    lam = _level_scale(g, beta)
    w3 = place_rows(g, lam)
    layers = [FloatLayer("knee", w1.astype(np.float32), np.ones(len(w1), np.float32)),
              FloatLayer("compress", w2.astype(np.float32), np.ones(len(w2), np.float32)),
              FloatLayer("place", w3.astype(np.float32), np.ones(len(w3), np.float32))]
    params = {"strength": round(s, 6), "peakiness": round(frame_peakiness(c), 6)}
    if lam > 0:  # maps without it (and older maps) score exactly as before
        params.update({"level": round(beta, 6), "level_scale": float(lam)})
    return ChainNetwork("template", layers, 1.0, params)


def quantize_chain(net: ChainNetwork, reference_counts: np.ndarray, target_spikes: float = 200.0,
                   place_scale: float | None = None) -> chipmod.ChipNetwork:
    """Quantise a float chain to Speck2f integers and set the float thresholds to match.

    One weight scale per layer maps its largest |weight| to 127; one int16 threshold per
    layer makes the busiest neuron fire about ``target_spikes`` per bin on the map traverse
    (as :func:`lensd.core.chip.quantize`), computed on the integer counts of the layer before.
    The membrane's lower bound is minus one threshold. Afterwards each float layer's
    threshold is ``scale * thr_int``, so :func:`infer_chain` gives the chip's expected counts.
    ``place_scale`` fixes the place layer's weight scale (so that places added later by
    :func:`extend_places` share it).
    """
    x = np.asarray(reference_counts, dtype=np.float64) * float(net.input_scale)
    out = []
    for j, l in enumerate(net.layers):
        w = np.asarray(l.w, np.float64)
        s = float(np.abs(w).max()) / 127.0 or 1.0
        if j == len(net.layers) - 1 and place_scale is not None:
            s = float(place_scale)
        q = np.clip(np.rint(w / s), -128, 127).astype(np.int8)
        drive = np.maximum(x @ q.T.astype(np.float64), 0)
        t = chipmod._fit_threshold(drive, target_spikes)
        out.append(chipmod.ChipLayer(l.name, q, np.full(len(q), t, np.int16), -t, 0, s))
        x = np.floor(drive / t)
    net.layers = [FloatLayer(l.name, l.w, np.full(len(l.w), c.scale * int(c.thr[0]), np.float32))
                  for l, c in zip(net.layers, out)]
    return chipmod.ChipNetwork.from_layers(out)


def extend_places(net: ChainNetwork, chip: chipmod.ChipNetwork, new_counts: np.ndarray):
    """Add places to a template map: one new place-layer row per new count vector.

    The new rows are the new places' templates (same features, same compression strength),
    quantised with the place layer's existing weight scale and threshold, so the old places'
    neurons are untouched and old and new counts stay comparable. Returns the new float and
    chip networks (the caller adds the :class:`~lensd.io.mapfile.Place` entries and recalibrates).
    """
    if net.kind != "template":
        raise ValueError(f"extend_places works on template maps, not {net.kind!r}")
    c = np.asarray(new_counts, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != net.shape[0]:
        raise ValueError(f"expected new counts (n, {net.shape[0]}), got shape {c.shape}")
    w_new = place_rows(features(net, c), float(net.params.get("level_scale", 0.0))).astype(np.float32)
    last_f, last_c = net.layers[-1], chip.layers[-1]
    q_new = np.clip(np.rint(w_new / last_c.scale), -128, 127).astype(np.int8)
    f_layer = FloatLayer(last_f.name, np.concatenate([last_f.w, w_new]),
                         np.concatenate([last_f.thr, np.full(len(c), last_f.thr[0], np.float32)]))
    c_layer = chipmod.ChipLayer(last_c.name, np.concatenate([last_c.w, q_new]),
                                np.concatenate([last_c.thr, np.full(len(c), last_c.thr[0], np.int16)]),
                                last_c.vmin, last_c.leak, last_c.scale)
    new_net = ChainNetwork(net.kind, list(net.layers[:-1]) + [f_layer], net.input_scale, dict(net.params))
    return new_net, chipmod.ChipNetwork.from_layers(list(chip.layers[:-1]) + [c_layer])
