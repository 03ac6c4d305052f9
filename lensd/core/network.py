"""The LENS network in floating point: architecture, training, inference.

Input -> feature -> output, integrate-and-fire. One output neuron per place.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LensNetwork:
    """A trained (or imported) LENS network in float32.

    ``w_feat`` is (features, inputs), ``w_out`` is (places, features): row ``j`` holds the
    input weights of neuron ``j``. Thresholds are per neuron spike thresholds in the same
    units as the weighted input. ``input_scale`` maps event counts per bin to network input
    units (x = counts * input_scale); the frame path and the chip path both use it.
    """

    w_feat: np.ndarray
    w_out: np.ndarray
    thr_feat: np.ndarray
    thr_out: np.ndarray
    input_scale: float = 1.0 / 255.0

    @property
    def shape(self) -> tuple[int, int, int]:
        """(inputs, features, places)."""
        return (int(self.w_feat.shape[1]), int(self.w_feat.shape[0]), int(self.w_out.shape[0]))


@dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters; defaults are the paper's Table S1.

    ``theta_max`` bounds the uniform initial thresholds, ``rate_*`` are the intrinsic
    threshold plasticity firing-rate targets (spread linearly across the layer's neurons),
    ``p_exc``/``p_inh`` the connection probabilities of the sparse feature layer.
    """

    features: int = 63
    epochs_feat: int = 64
    epochs_out: int = 128
    theta_max_feat: float = 0.75
    theta_max_out: float = 0.5
    eta_stdp: float = 0.01
    eta_itp: float = 0.02
    rate_feat: tuple[float, float] = (0.4, 0.6)
    rate_out: tuple[float, float] = (0.5, 0.5)
    p_exc: float = 0.35
    p_inh: float = 0.75
    p_exc_out: float = 1.0
    p_inh_out: float = 1.0
    inh_homeostasis: float = 50.0  # the original's inhibitory homeostasis gain (x eta)
    batch: int = 16
    # lensd's departures from the original, each switchable for comparison:
    centre_pre: bool = True  # delta rule on per-sample centred presynaptic activity
    signed_out: bool = True  # output weights may change sign (Speck weights are signed int8)
    seed: int = 0

    def as_dict(self) -> dict:
        from dataclasses import asdict

        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def _init_layer(rng: np.random.Generator, n_out: int, n_in: int, p_exc: float, p_inh: float):
    """Sparse excitatory and inhibitory weights, each row L1-normalised (the paper's init).

    Excitatory weights ~ N(0.5, 1/6) clipped at 0, inhibitory ~ N(-0.5, 1/6) clipped at 0,
    each kept with its connection probability. The original normalised by the L1 norm of
    the last row only (an indexing slip); every row by its own norm is what was meant.
    """
    exc = np.clip(rng.normal(0.5, 1 / 6, (n_out, n_in)), 0, None) * (rng.random((n_out, n_in)) < p_exc)
    inh = np.clip(rng.normal(-0.5, 1 / 6, (n_out, n_in)), None, 0) * (rng.random((n_out, n_in)) < p_inh)
    for w in (exc, inh):
        n = np.abs(w).sum(axis=1, keepdims=True)
        w /= np.where(n > 0, n, 1.0)
    w = exc + inh
    return w, w > 0, w < 0


def _anneal(eta0: float, step: int, total: int) -> float:
    """The paper's learning-rate annealing: eta0 * ((T - t) / T)^2."""
    return eta0 * (max(total - step, 0) / total) ** 2


def _rates(lo_hi: tuple[float, float], n: int) -> np.ndarray:
    lo, hi = lo_hi
    return lo + (hi - lo) * (np.arange(1, n + 1) / n)


def ordered_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` (float64) with every entry summed over the inner index in order, 0, 1, 2, ...

    Plain multiplies and adds, each rounded once, so the result has the same bits on every
    CPU, BLAS build and thread count. A BLAS matrix product splits and reorders its sums by
    machine (SIMD width, blocking, threads); the STDP rules' thresholds and clips turn such a
    last-bit difference into a different network after a few epochs, so the same drive and
    seed gave other maps (and other Recall@1) on another machine. O(inner) numpy calls on
    (rows x columns) arrays: the training's products are small."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[0]:
        raise ValueError(f"cannot multiply shapes {a.shape} and {b.shape}")
    out = np.zeros((a.shape[0], b.shape[1]))
    for k in range(a.shape[1]):
        out += np.multiply.outer(a[:, k], b[k])
    return out


def ordered_sum(a: np.ndarray) -> np.ndarray:
    """The sum over the first axis in order (row 0, then 1, ...): numpy's own reductions
    group their partial sums by the CPU's vector width (see :func:`ordered_dot`)."""
    a = np.asarray(a, dtype=np.float64)
    out = np.zeros(a.shape[1:])
    for row in a:
        out += row
    return out


def feature_response(w_feat: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Feature layer activity for inputs (N, I): the IAF rate, relu(W x)."""
    return np.maximum(ordered_dot(x, np.asarray(w_feat).T), 0.0)


def output_response(w_out: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Output layer activity for features (N, F): relu(W f)."""
    return np.maximum(ordered_dot(f, np.asarray(w_out).T), 0.0)


def train_feature_layer(x: np.ndarray, cfg: TrainConfig, rng: np.random.Generator, progress=None):
    """Unsupervised STDP with intrinsic threshold plasticity, input -> feature.

    The update rules are the paper's (an active synapse onto an active neuron moves the
    neuron's clamped output towards 0.5; inhibitory homeostasis scales inhibition with the
    neuron's drive), applied to mini-batches: the summed per-sample updates of a batch are
    applied at once, which to first order is the original's batch-size-1 loop and is ~1000x
    faster. Intrinsic plasticity compares the neuron's actual activity with its target (the
    original compared a never-updated zero vector, so thresholds fell whatever the
    activity). Thresholds keep the paper's floor of 0; with the balanced excitatory and
    inhibitory init a feature's mean drive is ~0, so at the default targets [0.4, 0.6]
    activity stays below target and thresholds still end on that floor on real data —
    letting them go negative (a bias) meets the targets but the chip has no bias, and
    Recall@1 on Brisbane drops (0.87 -> 0.82 at L=30), so the floor stays.
    """
    n, n_in = x.shape
    w, exc, inh = _init_layer(rng, cfg.features, n_in, cfg.p_exc, cfg.p_inh)
    thr = rng.uniform(0, cfg.theta_max_feat, cfg.features)
    target = _rates(cfg.rate_feat, cfg.features)
    total = cfg.epochs_feat * n
    step = 0
    for epoch in range(cfg.epochs_feat):
        order = rng.permutation(n)
        for b in range(0, n, cfg.batch):
            xb = x[order[b : b + cfg.batch]]
            eta = _anneal(cfg.eta_stdp, step, total)
            eta_ip = _anneal(cfg.eta_itp, step, total)
            drive = ordered_dot(xb, w.T)  # (B, F) before threshold
            post = np.clip(drive - thr, 0.0, 1.0)
            gate = (post > 0) * (0.5 - post)  # (B, F)
            dw = eta * ordered_dot(gate.T, xb > 0)  # (F, I): sum over the batch
            w += np.where(exc, dw, 0.0) - np.where(inh, dw, 0.0)
            w = np.where(exc, np.clip(w, 1e-6, 10), np.where(inh, np.clip(w, -10, -1e-6), 0.0))
            thr = np.maximum(thr + eta_ip * ordered_sum(post - target), 0.0)
            w = np.where(inh, w * (1.0 + cfg.inh_homeostasis * eta * ordered_sum(drive))[:, None], w)
            w = np.where(inh, np.clip(w, -10, -1e-6), w)
            step += len(xb)
        if progress:
            progress(epoch + 1, cfg.epochs_feat, "feature")
    return w, thr


def train_output_layer(f: np.ndarray, cfg: TrainConfig, rng: np.random.Generator, rate_prev: np.ndarray, progress=None):
    """Supervised delta rule with a forced spike, feature -> output (one neuron per place).

    Sample r forces output neuron r to 0.5: its weights grow along the (rate-modulated)
    presynaptic activity until its output reaches the target, and only that neuron's row
    learns from sample r. So every row sees only its own sample and the rows can be updated
    all at once per epoch (exactly the original's per-sample rule, its learning rate taken
    at the step the shuffled sample would have been shown).
    """
    n, n_feat = f.shape
    w, exc, inh = _init_layer(rng, n, n_feat, cfg.p_exc_out, cfg.p_inh_out)
    thr = rng.uniform(0, cfg.theta_max_out, n)
    target = _rates(cfg.rate_out, n)
    # Presynaptic trace: centred per sample (a place is told apart by which features are
    # above its own mean, not by how busy the second was), then modulated by the feature's
    # target rate as in the original (low firing-rate features learn faster).
    mpre = f - (ordered_sum(f.T) / n_feat)[:, None] if cfg.centre_pre else f
    mpre = mpre / np.maximum(rate_prev, 1e-6)
    total = cfg.epochs_out * n
    for epoch in range(cfg.epochs_out):
        pos = rng.permutation(n)  # where each sample falls in this epoch's shuffle
        step = epoch * n + pos
        eta = cfg.eta_stdp * (np.maximum(total - step, 0) / total) ** 2
        eta_ip = cfg.eta_itp * (np.maximum(total - step, 0) / total) ** 2
        own = ordered_sum((w * f).T)  # each neuron's drive on its own sample
        post = np.clip(own - thr, 0.0, 1.0)
        xdiff = np.clip(target - post, 0.0, 1.0)
        dw = (eta * xdiff)[:, None] * mpre
        if cfg.signed_out:
            w = np.clip(w + dw, -10, 10)
        else:  # the original: excitatory weights stay > 0, inhibitory < 0
            w += np.where(exc, dw, 0.0) + np.where(inh, dw, 0.0)
            w = np.where(exc, np.clip(w, 1e-6, 10), np.where(inh, np.clip(w, -10, -1e-6), 0.0))
        thr = np.maximum(thr + eta_ip * (post - target), 0.0)
        if progress:
            progress(epoch + 1, cfg.epochs_out, "output")
    return w, thr


def train(counts: np.ndarray, cfg: TrainConfig = TrainConfig(), input_scale: float | None = None, progress=None) -> LensNetwork:
    """Train a LENS network on one event-count vector per place (N places x I inputs).

    ``input_scale`` maps counts to [0, 1] network inputs (default: 1 / the 99.5th
    percentile of the counts, so a saturated 8-bit frame gives 1/255-ish). The same scale is
    used at inference on frames and folded into the chip thresholds, so training and
    inference see one encoding (the original trained on gamma-stretched analog frames and
    ran inference on a rate code of raw intensities). Deterministic for ``cfg.seed``: the
    same bits on every machine (the sums in fixed order, :func:`ordered_dot`).
    """
    c = np.asarray(counts, dtype=np.float64)
    if c.ndim != 2 or len(c) < 1:
        raise ValueError(f"counts must be (places, inputs), got shape {c.shape}")
    if not np.isfinite(c).all() or (c < 0).any():
        raise ValueError("counts must be finite and non-negative")
    if input_scale is None:
        top = float(np.percentile(c, 99.5))
        input_scale = 1.0 / top if top > 0 else 1.0
    x = c * input_scale
    rng = np.random.default_rng(cfg.seed)
    w1, thr1 = train_feature_layer(x, cfg, rng, progress)
    f = feature_response(w1, x)
    w2, thr2 = train_output_layer(f, cfg, rng, _rates(cfg.rate_feat, cfg.features), progress)
    return LensNetwork(
        w_feat=w1.astype(np.float32),
        w_out=w2.astype(np.float32),
        thr_feat=thr1.astype(np.float32),
        thr_out=thr2.astype(np.float32),
        input_scale=float(input_scale),
    )


def infer(net: LensNetwork, counts: np.ndarray) -> np.ndarray:
    """Float inference: output activity (N, P) for event counts (N, I), the IAF rate model.

    An integrate-and-fire neuron with reset by subtraction fires at a rate proportional to
    its rectified drive, so over a bin its spike count is relu(W x) in threshold units;
    computing that directly gives the float path without time steps and without ties.
    """
    x = np.asarray(counts, dtype=np.float64) * net.input_scale
    return output_response(net.w_out.astype(np.float64), feature_response(net.w_feat.astype(np.float64), x))
