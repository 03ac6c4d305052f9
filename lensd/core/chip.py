"""Speck2f numerics: quantisation, integer inference, fits-on-chip, the software Speck."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ChipNetwork:
    """A place network as the Speck2f runs it: integers only, a chain of dense layers.

    Weights are int8 (out x in); thresholds int16 per neuron; ``vmin`` is the lower bound of
    the int16 membrane state; ``leak`` is subtracted from every positive membrane state per
    slow-clock tick (0 = pure IAF). ``scale`` is the float value of one weight step of that
    layer (float weight ~= int weight * scale), kept so that a chip network can be compared
    to the float one it came from.

    The paper's STDP model is two layers (feature, output) and is built from the ``*_feat``
    / ``*_out`` fields, as before; any other chain (one layer or more) is built with
    :meth:`from_layers` and then ``chain`` holds it, the ``*_feat`` fields mirroring its first
    layer and the ``*_out`` fields its last (the place layer). Consumers that must not care
    how many layers a map kind has iterate :attr:`layers`.
    """

    w_feat: np.ndarray  # int8 (F, I)
    w_out: np.ndarray  # int8 (P, F)
    thr_feat: np.ndarray  # int16 (F,)
    thr_out: np.ndarray  # int16 (P,)
    vmin_feat: int = -1
    vmin_out: int = -1
    leak_feat: int = 0
    leak_out: int = 0
    scale_feat: float = 1.0
    scale_out: float = 1.0
    chain: tuple["ChipLayer", ...] | None = None

    @classmethod
    def from_layers(cls, layers) -> "ChipNetwork":
        """A chip network of any chain of :class:`ChipLayer` (input side first, places last)."""
        layers = tuple(layers)
        if not layers:
            raise ValueError("a chip network needs at least one layer")
        for a, b in zip(layers, layers[1:]):
            if b.w.shape[1] != a.w.shape[0]:
                raise ValueError(f"layer '{b.name}' takes {b.w.shape[1]} inputs but '{a.name}' gives {a.w.shape[0]}")
        first, last = layers[0], layers[-1]
        return cls(first.w, last.w, first.thr, last.thr, first.vmin, last.vmin, first.leak, last.leak,
                   first.scale, last.scale, chain=layers)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(inputs, inputs of the place layer, places); for two layers (inputs, features, places)."""
        ls = self.layers
        return (int(ls[0].w.shape[1]), int(ls[-1].w.shape[1]), int(ls[-1].w.shape[0]))

    @property
    def layers(self) -> tuple["ChipLayer", ...]:
        """The network as a chain of dense integer layers, input side first. Every consumer
        that must not care how many layers a map kind has (the chip configuration, the fit
        check's layer names) reads this."""
        if self.chain is not None:
            return self.chain
        return (
            ChipLayer("feature", self.w_feat, self.thr_feat, self.vmin_feat, self.leak_feat, self.scale_feat),
            ChipLayer("output", self.w_out, self.thr_out, self.vmin_out, self.leak_out, self.scale_out),
        )


@dataclass(frozen=True)
class ChipLayer:
    """One dense integer layer: ``w`` int8 (out, in), ``thr`` int16 (out,), the membrane's
    lower bound ``vmin``, the leak per slow-clock tick, and the float value of one weight step.
    ``name`` matches the fit check's layer name (:func:`chain_layer_specs`)."""

    name: str
    w: np.ndarray
    thr: np.ndarray
    vmin: int
    leak: int
    scale: float


@dataclass(frozen=True)
class GraphNode:
    """One core of a :class:`ChipGraph`: its layer, the node it reads (-1: the input), and
    where its spikes land among the places (``offset``; None: not a place core)."""

    layer: ChipLayer
    source: int
    offset: int | None = None


@dataclass(frozen=True)
class ChipGraph:
    """A network as the chip's cores and routes: nodes in order (each reads an earlier one
    or, the first, the input), some of them place cores. What a split configuration reads
    back as (:func:`lensd.devices.speck_config.read_graph`); :class:`SoftSpeck` runs it.
    :func:`split_graph` makes one from a chain and a fit report."""

    nodes: tuple[GraphNode, ...]

    @property
    def layers(self) -> tuple[ChipLayer, ...]:
        return tuple(n.layer for n in self.nodes)

    @property
    def places(self) -> int:
        return sum(int(n.layer.w.shape[0]) for n in self.nodes if n.offset is not None)

    @property
    def shape(self) -> tuple[int, int, int]:
        outs = [n for n in self.nodes if n.offset is not None]
        return (int(self.nodes[0].layer.w.shape[1]), int(outs[0].layer.w.shape[1]), self.places)


def relay_layer(channels: int, name: str = "relay") -> ChipLayer:
    """An identity core: weight 1 per channel, threshold 1, so every spike in is one out."""
    return ChipLayer(name, np.eye(channels, dtype=np.int8), np.ones(channels, np.int16), -1, 0, 1.0)


def split_graph(chip: ChipNetwork, fit: "FitReport") -> ChipGraph:
    """The chain ``chip`` as the cores ``fit`` puts it on (its place layer in parts, with
    relays), as a :class:`ChipGraph` (an unsplit fit gives the chain itself)."""
    layers = list(chip.layers)
    nodes = [GraphNode(l, j - 1) for j, l in enumerate(layers[:-1])]
    last = layers[-1]
    if not fit.split:
        return ChipGraph(tuple(nodes) + (GraphNode(last, len(nodes) - 1, 0),))
    src = len(nodes) - 1
    c = int(last.w.shape[1])
    by_core = {p.core: p for p in fit.parts}
    relay_of = {rc: j for j, rc in enumerate(fit.relays)}
    core_of_src = fit.cores[layers[-2].name]
    node_of_core = {core_of_src: src}
    todo = [core_of_src]
    while todo:
        here = todo.pop(0)
        for dst in fit.routes.get(here, []):
            if dst in by_core:
                p = by_core[dst]
                part = ChipLayer(f"{last.name}#{fit.parts.index(p)}" if p is not fit.parts[0] else last.name,
                                 last.w[p.start:p.stop], last.thr[p.start:p.stop], last.vmin, last.leak, last.scale)
                nodes.append(GraphNode(part, node_of_core[here], p.start))
            else:
                nodes.append(GraphNode(relay_layer(c, f"relay#{relay_of[dst]}"), node_of_core[here]))
                node_of_core[dst] = len(nodes) - 1
                todo.append(dst)
    return ChipGraph(tuple(nodes))


INT8 = (-128, 127)
INT16 = (-32768, 32767)


def _fit_threshold(drive: np.ndarray, target: float) -> int:
    """A per-layer integer threshold giving about ``target`` spikes per bin at full drive."""
    top = float(np.percentile(drive, 99.5)) if drive.size else 0.0
    return int(np.clip(np.ceil(top / max(target, 1.0)), 1, INT16[1]))


def quantize(
    net,
    reference_counts: np.ndarray | None = None,
    *,
    target_feat_spikes: float = 200.0,
    target_out_spikes: float = 200.0,
) -> ChipNetwork:
    """Quantise a float :class:`~lensd.core.network.LensNetwork` to Speck2f integers.

    One scale per layer maps the layer's largest |weight| to 127 (8-bit signed). Each layer
    gets one int16 threshold, chosen so that the busiest neuron fires about
    ``target_*_spikes`` times per bin on the mapping traverse (``reference_counts``: event
    counts per input per bin, (N, I)); the float model's per-neuron thresholds are biases
    the chip does not have, so they are not carried over. More spikes per bin means finer
    counts and fewer ties between places, at the price of more spikes on the chip: 200 is
    well inside the chip's spike budget at one bin per second. The lower bound of the
    membrane state is minus one threshold, as the original's ``max(v, -1)``.
    """
    w1 = np.asarray(net.w_feat, dtype=np.float64)
    w2 = np.asarray(net.w_out, dtype=np.float64)
    s1 = float(np.abs(w1).max()) / 127.0 or 1.0
    s2 = float(np.abs(w2).max()) / 127.0 or 1.0
    q1 = np.clip(np.rint(w1 / s1), *INT8).astype(np.int8)
    q2 = np.clip(np.rint(w2 / s2), *INT8).astype(np.int8)
    if reference_counts is None:  # no data: assume inputs up to 1/input_scale events per bin
        reference_counts = np.full((1, w1.shape[1]), 1.0 / max(net.input_scale, 1e-12))
    c = np.asarray(reference_counts, dtype=np.float64)
    d1 = np.maximum(c @ q1.T.astype(np.float64), 0)
    t1 = _fit_threshold(d1, target_feat_spikes)
    d2 = np.maximum(np.floor(d1 / t1) @ q2.T.astype(np.float64), 0)
    t2 = _fit_threshold(d2, target_out_spikes)
    return ChipNetwork(
        w_feat=q1,
        w_out=q2,
        thr_feat=np.full(w1.shape[0], t1, dtype=np.int16),
        thr_out=np.full(w2.shape[0], t2, dtype=np.int16),
        vmin_feat=-t1,
        vmin_out=-t2,
        scale_feat=s1,
        scale_out=s2,
    )


def spread_counts(counts: np.ndarray, steps: int) -> np.ndarray:
    """Spread per-bin event counts (N, I) evenly over ``steps`` time steps: (steps, N, I).

    Pixel i with c events spikes at the steps where floor((t+1) c / T) > floor(t c / T),
    at most once per step while c <= T (more events than steps pile up, as on a busy
    chip). Deterministic, unlike the original's random rate code, so no seed decides a match.
    """
    c = np.asarray(counts, dtype=np.int64)
    t = np.arange(steps + 1, dtype=np.int64)[:, None, None]
    cum = (t * c[None]) // steps
    return np.diff(cum, axis=0).astype(np.int32)


def run_frames(chip: ChipNetwork, counts: np.ndarray, steps: int = 50, carry: bool = True) -> np.ndarray:
    """Integer inference on per-bin event counts: output spike counts (N, P).

    Each bin's events are spread evenly over ``steps`` time steps (:func:`spread_counts`;
    50 steps = the software Speck's 20 ms steps in a 1 s bin) and run through exactly the
    software Speck's dynamics (:func:`_step_layers`), so a map calibrated on frames
    behaves the same when the daemon feeds it events. With ``carry`` the membrane state
    carries over from bin to bin, as on the chip; without, every bin starts from zero.
    """
    c = np.asarray(counts)
    i_, _, p_ = chip.shape
    if c.ndim != 2 or c.shape[1] != i_:
        raise ValueError(f"expected counts of shape (N, {i_}), got {c.shape}")
    sp = SoftSpeck(chip)
    out = np.zeros((len(c), p_), np.int32)
    w1 = sp._wf[0]
    per_step = spread_counts(c, steps).astype(np.float32)  # (steps, N, I)
    drive = np.clip(per_step @ w1, -32768.0, 32767.0)  # (steps, N, F)
    for b in range(len(c)):
        if not carry:
            sp.reset()
        out[b] = _step_layers(sp, drive[:, b, :], np.arange(steps) + b * steps).sum(axis=0)
    return out


def run_rates(chip: ChipNetwork, counts: np.ndarray) -> np.ndarray:
    """The chain's rate model in float: per layer ``max(W x, 0) / thr`` on whole-bin counts.

    What the integer dynamics approximate when a bin's drive is spread evenly (the
    integer counts equal it within the quantisation bound, see the tests); used to check
    the chip numerics and as a cheap float path for chain maps.
    """
    x = np.asarray(counts, dtype=np.float64)
    for l in chip.layers:
        x = np.maximum(x @ l.w.astype(np.float64).T, 0.0) / l.thr.astype(np.float64)
    return x


SPIKE_DTYPE = np.dtype([("t", "<i8"), ("place", "<u2")])


class SoftSpeck:
    """The software Speck2f: the configured network run event by event, in chip integers.

    Input events (already through the DVS front end: time in µs and input index) add their
    int8 weight column to the feature layer's membrane state; a neuron at or above its
    threshold spikes and is reduced by the threshold (several times if the state holds
    several thresholds); state is clamped below at ``vmin``; ``leak`` is taken from every
    positive state once per slow-clock tick. Feature spikes drive the output layer the same
    way. Output spikes come back as ``SPIKE_DTYPE`` records ``(t, place)``: what the chip's
    output stream gives, so the daemon counts them per bin in exactly one way.

    Why time steps: events within one ``step_us`` (default 20 ms, 50 steps per 1 s bin) are applied together.
    On the chip they are applied one by one; grouping changes when, inside a step, a
    neuron crosses threshold, never how much charge it received. That is what makes the
    simulation fast enough (>= 100x real time) to be the daemon's default device. State
    carries over between calls and bins, as on the chip; :meth:`reset` clears it (a new map).
    """

    def __init__(self, chip: ChipNetwork, step_us: int = 20_000, tick_us: int = 1000):
        self.chip = chip
        self.step_us = int(step_us)
        self.tick_us = int(tick_us)
        layers = chip.layers
        self._graph = chip.nodes if isinstance(chip, ChipGraph) else None
        self._wf = [l.w.astype(np.float32).T.copy() for l in layers]  # (in, out) per layer
        self._tf = [l.thr.astype(np.float32) for l in layers]
        self._vmin = [float(l.vmin) for l in layers]
        self._leaks = [int(l.leak) for l in layers]
        self.n_inputs = chip.shape[0]
        self.reset()

    def reset(self) -> None:
        # float32 holding integers: exact below 2**24, and the state is clamped to int16
        self._v = [np.zeros(l.w.shape[0], np.float32) for l in self.chip.layers]
        self._last_step: int | None = None
        self.input_events = 0
        self.output_spikes = 0

    def _leak(self, v: np.ndarray, leak: int, steps_elapsed: int) -> None:
        if leak and steps_elapsed > 0:
            ticks = steps_elapsed * self.step_us // max(self.tick_us, 1)
            np.subtract(v, np.minimum(np.maximum(v, 0), leak * ticks), out=v)

    def feed(self, t: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Run time-sorted input events (µs, input index) through; return output spikes.

        Steps are on a fixed grid (t // step_us), so feeding a stream in pieces gives the
        same spikes as feeding it at once as long as no piece ends inside a step.
        """
        t = np.asarray(t, dtype=np.int64)
        idx = np.asarray(idx, dtype=np.int64)
        if len(t) == 0:
            return np.zeros(0, SPIKE_DTYPE)
        if idx.min() < 0 or idx.max() >= self.n_inputs:
            raise ValueError(f"input index outside 0..{self.n_inputs - 1}")
        step = t // self.step_us
        starts = np.r_[0, np.nonzero(np.diff(step))[0] + 1]
        # All of a step's input charge at once: one gather and one segmented sum for the
        # whole call; the Python loop below only thresholds. float32 keeps the matmuls in
        # BLAS and is exact for these integer sums (|x| < 2**24).
        drive = np.add.reduceat(self._wf[0][idx], starts, axis=0)
        np.clip(drive, -32768.0, 32767.0, out=drive)  # one step's input is int16 too
        fired = _step_layers(self, drive, step[starts])
        ks, ps = np.nonzero(fired)
        reps = fired[ks, ps].astype(np.int64)
        t_step = step[starts[ks]] * self.step_us + self.step_us - 1
        out_t = [np.repeat(t_step, reps)]
        out_p = [np.repeat(ps, reps)]
        self._last_step = int(step[-1])
        self.input_events += len(t)
        spikes = np.zeros(sum(len(x) for x in out_p), SPIKE_DTYPE)
        if out_p:
            spikes["t"] = np.concatenate(out_t)
            spikes["place"] = np.concatenate(out_p)
        self.output_spikes += len(spikes)
        return spikes


def _step_layers(sp: "SoftSpeck", drive: np.ndarray, step_index: np.ndarray) -> np.ndarray:
    """The chip's integer dynamics, one time step at a time; place-layer spikes (steps, P).

    ``drive`` (steps, F) is each step's summed input charge to the first layer; every later
    layer of the chain is driven by the spikes of the one before it. Shared by
    :class:`SoftSpeck` (events) and :func:`run_frames` (event counts), so the frame path and
    the event path are one implementation of the chip's numerics, for any number of layers.
    """
    if getattr(sp, "_graph", None) is not None:
        return _step_graph(sp, drive, step_index)
    vs, ws, ts, vmins, leaks = sp._v, sp._wf, sp._tf, sp._vmin, sp._leaks
    leaky = any(leaks)
    last = len(vs) - 1
    fired = np.zeros((len(drive), vs[-1].size), np.float32)  # place-layer spikes per step
    ns = [np.empty_like(v) for v in vs]
    tmps = [np.empty_like(v) for v in vs]
    for k in range(len(drive)):
        if leaky:
            s = int(step_index[k])
            if sp._last_step is not None:
                gap = s - sp._last_step
                for v, lk in zip(vs, leaks):
                    sp._leak(v, lk, gap)
            sp._last_step = s
        x = drive[k]
        for j in range(len(vs)):
            v = vs[j]
            n = fired[k] if j == last else ns[j]
            # ufuncs with out= only: np.clip and np.where allocate and cost ~10 us a call
            if j == 0:
                v += x
            else:
                v += x @ ws[j]
            np.maximum(v, vmins[j], out=v)
            np.minimum(v, 32767.0, out=v)  # the 16-bit state saturates
            np.floor_divide(v, ts[j], out=n)
            np.maximum(n, 0.0, out=n)  # v >= -thr, so only -1 needs lifting to 0
            if j < last and not n.any():
                break
            np.multiply(n, ts[j], out=tmps[j])
            v -= tmps[j]
            x = n
    return fired


def _step_graph(sp: "SoftSpeck", drive: np.ndarray, step_index: np.ndarray) -> np.ndarray:
    """:func:`_step_layers` for a :class:`ChipGraph`: every core, in node order, driven by
    the spikes of the node it reads in the same step; place cores write their share."""
    nodes = sp._graph
    vs, ws, ts, vmins, leaks = sp._v, sp._wf, sp._tf, sp._vmin, sp._leaks
    leaky = any(leaks)
    fired = np.zeros((len(drive), sp.chip.places), np.float32)
    for k in range(len(drive)):
        if leaky:
            s = int(step_index[k])
            if sp._last_step is not None:
                for v, lk in zip(vs, leaks):
                    sp._leak(v, lk, s - sp._last_step)
            sp._last_step = s
        out: list[np.ndarray | None] = [None] * len(nodes)
        for j, node in enumerate(nodes):
            x = drive[k] if node.source < 0 else out[node.source]
            v = vs[j]
            v += x if node.source < 0 else x @ ws[j]
            np.maximum(v, vmins[j], out=v)
            np.minimum(v, 32767.0, out=v)
            n = np.maximum(np.floor_divide(v, ts[j]), 0.0)
            v -= n * ts[j]
            out[j] = n
            if node.offset is not None:
                fired[k, node.offset:node.offset + n.size] = n
    return fired


def count_spikes(spikes: np.ndarray, n_places: int, t0: int, bin_us: int, n_bins: int) -> np.ndarray:
    """Count output spikes per place per bin: (n_bins, n_places) int32 from ``SPIKE_DTYPE``."""
    b = (spikes["t"] - t0) // bin_us
    keep = (b >= 0) & (b < n_bins) & (spikes["place"] < n_places)
    flat = b[keep] * n_places + spikes["place"][keep].astype(np.int64)
    return np.bincount(flat, minlength=n_bins * n_places).reshape(n_bins, n_places).astype(np.int32)


# --- Does it fit on the chip? -------------------------------------------------------------

KI = 1024
#: Speck2f cores: (kernel memory, neuron memory), in words, cores 0..8.
SPECK2F_CORES: tuple[tuple[int, int], ...] = (
    (16 * KI, 64 * KI), (16 * KI, 64 * KI), (16 * KI, 64 * KI),
    (32 * KI, 32 * KI), (32 * KI, 32 * KI),
    (64 * KI, 16 * KI), (64 * KI, 16 * KI),
    (16 * KI, 16 * KI), (16 * KI, 16 * KI),
)


def _clog2(n: int) -> int:
    return max(0, int(np.ceil(np.log2(max(int(n), 1)))))


@dataclass(frozen=True)
class LayerSpec:
    """One layer as a Speck core sees it: a convolution (a dense layer is a convolution
    whose kernel covers its whole input).

    ``c`` input channels, kernel ``kx`` x ``ky``, ``f`` output channels of ``fx`` x ``fy``.
    """

    name: str
    c: int
    kx: int
    ky: int
    f: int
    fx: int = 1
    fy: int = 1

    @property
    def kernel_memory(self) -> int:
        return self.c * 2 ** (_clog2(self.kx * self.ky) + _clog2(self.f))

    @property
    def neuron_memory(self) -> int:
        return self.f * 2 ** (_clog2(self.fy) + _clog2(self.fx))


def lens_layers(inputs: int, features: int, places: int, input_shape=None, selection=None) -> list[LayerSpec]:
    """The LENS network as chip layers: optional selection conv, feature, output.

    ``input_shape`` (w, h) of the network input grid (default: square of ``inputs``);
    ``selection`` (roi_w, roi_h, stride) adds the stride-k centre-pixel convolution that
    turns the ROI into that grid on the chip itself.
    """
    if input_shape is None:
        side = int(round(np.sqrt(inputs)))
        input_shape = (side, side) if side * side == inputs else (inputs, 1)
    w, h = input_shape
    layers = []
    if selection is not None:
        _, _, k = selection
        layers.append(LayerSpec("selection", 1, k, k, 1, w, h))
    layers.append(LayerSpec("feature", 1, w, h, features))
    layers.append(LayerSpec("output", features, 1, 1, places))
    return layers


@dataclass(frozen=True)
class PlacePart:
    """One core's share of a split place layer: places ``start`` .. ``stop - 1`` on ``core``."""

    core: int
    start: int
    stop: int


@dataclass
class FitReport:
    """Where a network goes on the chip, or why it does not.

    ``cores`` names a core for every layer. A place layer too big for one core is *split*
    (:func:`check_fit`): ``parts`` then lists its cores and place ranges (``cores`` names
    the first part's core for the layer), ``relays`` the cores that only copy the layer
    before it to more destinations (a core sends to two [DOC speck2f-samna-ros2.md 1b,
    ``destinations[j], j = 0,1``]), and ``routes`` every destination list from the layer
    before the place layer on: {core: [destination cores]}. Unsplit: all three empty.
    """

    fits: bool
    cores: dict[str, int]  # layer name -> core index, when it fits
    problems: list[str]
    layers: list[LayerSpec]
    parts: tuple[PlacePart, ...] = ()
    relays: tuple[int, ...] = ()
    routes: dict[int, list[int]] = field(default_factory=dict)

    @property
    def split(self) -> bool:
        return len(self.parts) > 1

    def core_table(self) -> dict[str, int]:
        """Every core the network uses, by name: the layers, then ``NAME#j`` for the place
        layer's parts after the first and ``relay#j`` for the relays (what a map records)."""
        out = dict(self.cores)
        if self.split:
            name = self.layers[-1].name
            for j, p in enumerate(self.parts[1:], 1):
                out[f"{name}#{j}"] = p.core
            for j, c in enumerate(self.relays):
                out[f"relay#{j}"] = c
        return out

    def describe(self) -> str:
        lines = []
        for l in self.layers:
            core = self.cores.get(l.name)
            if self.split and l is self.layers[-1]:
                where = ", ".join(f"core {p.core} places {p.start}..{p.stop - 1}" for p in self.parts)
                lines.append(f"{l.name:9s} c={l.c} f={l.f} split over {len(self.parts)} cores: {where}"
                             + (f"; relays on core(s) {', '.join(map(str, self.relays))}" if self.relays else ""))
                continue
            lines.append(
                f"{l.name:9s} c={l.c} k={l.kx}x{l.ky} f={l.f} out={l.fx}x{l.fy}: "
                f"kernel {l.kernel_memory} words, neurons {l.neuron_memory} words"
                + (f" -> core {core}" if core is not None else "")
            )
        lines.append("fits on Speck2f" if self.fits else "does NOT fit on Speck2f:")
        lines += [f"  - {p}" for p in self.problems]
        return "\n".join(lines)


#: output channels per core [DOC speck2f-samna-ros2.md 1b, hardware limits: up to 1024 features]
CORE_FEATURES = 1024


def _match(layers: list[LayerSpec], cores, free) -> dict[int, int] | None:
    """Each layer (by index) on its own core from ``free``, or None (backtracking)."""
    options = [[i for i in free if l.kernel_memory <= cores[i][0] and l.neuron_memory <= cores[i][1]
                and l.f <= CORE_FEATURES] for l in layers]
    order = sorted(range(len(layers)), key=lambda i: len(options[i]))
    got: dict[int, int] = {}
    used: set[int] = set()

    def place(k: int) -> bool:
        if k == len(order):
            return True
        i = order[k]
        for core in options[i]:
            if core not in used:
                used.add(core)
                got[i] = core
                if place(k + 1):
                    return True
                used.discard(core)
                del got[i]
        return False

    return dict(got) if place(0) else None


def place_capacity(channels: int, core: tuple[int, int], max_features: int = CORE_FEATURES) -> int:
    """The most place neurons reading ``channels`` inputs one core holds (kernel memory
    c x 2^ceil(log2 n) <= the core's, neuron memory n <= the core's, n <= 1024 features)."""
    km, nm = core
    if channels > km:
        return 0
    n = 1 << int(np.floor(np.log2(km // channels)))
    return int(min(n, nm, max_features))


#: the most cores a split place layer may take
MAX_SPLIT = 9


def _relay_spec(channels: int, j: int) -> LayerSpec:
    return LayerSpec(f"relay#{j}", channels, 1, 1, channels)


def _split_plans(pre: list[LayerSpec], channels: int, cores, places: int | None):
    """Feasible splits, fewest parts first, the largest capacity first within a count:
    (part cores, relay cores, pre assignment {index: core}, capacity). ``places`` None:
    every feasible split (to find the most places); else only the fewest parts that hold them."""
    from itertools import combinations

    n = len(cores)
    caps = [place_capacity(channels, c) for c in cores]
    for k in range(2, min(MAX_SPLIT, n - len(pre)) + 1):
        relays = [_relay_spec(channels, j) for j in range(k - 2)]
        if len(pre) + len(relays) + k > n:
            break
        found = []
        for parts in combinations(range(n), k):
            cap = sum(caps[i] for i in parts)
            if any(caps[i] == 0 for i in parts) or (places is not None and cap < places):
                continue
            free = [i for i in range(n) if i not in parts]
            got = _match(pre + relays, cores, free)
            if got is None:
                continue
            found.append((parts, [got[len(pre) + j] for j in range(len(relays))],
                          {i: got[i] for i in range(len(pre))}, cap))
        found.sort(key=lambda f: -f[3])
        yield from found
        if found and places is not None:
            return


def _share(places: int, caps: list[int]) -> list[int]:
    """Places per part in proportion to the parts' capacities (each within its own)."""
    total = sum(caps)
    share = [min(c, places * c // total) for c in caps]
    j = 0
    while sum(share) < places:
        if share[j % len(caps)] < caps[j % len(caps)]:
            share[j % len(caps)] += 1
        j += 1
    return share


def split_fit(layers: list[LayerSpec], cores=SPECK2F_CORES) -> FitReport | None:
    """The place layer (the last) split over as few cores as hold it, or None.

    The layer before it sends to two destinations; each further part costs one *relay*
    core (an identity 1 x 1 convolution, threshold 1, that re-sends the spikes it gets to
    two more destinations), so k parts take k - 2 relays: a comb, source -> (part 0, relay
    0) -> (part 1, relay 1) ... -> (part k-2, part k-1). The software Speck runs exactly
    that graph (:class:`ChipGraph`) and gives the unsplit layer's spikes (tested).
    """
    if len(layers) < 2:
        return None  # the DVS layer would have to fan out: not modelled
    pre, last = list(layers[:-1]), layers[-1]
    plan = next(_split_plans(pre, last.c, cores, last.f), None)
    if plan is None:
        return None
    parts_c, relays, pre_got, _ = plan
    caps = [place_capacity(last.c, cores[i]) for i in parts_c]
    share = _share(last.f, caps)
    parts, start = [], 0
    for core, n in zip(parts_c, share):
        parts.append(PlacePart(int(core), start, start + n))
        start += n
    source = pre_got[len(pre) - 1]
    routes: dict[int, list[int]] = {}
    hop = source
    for j, rc in enumerate(relays):
        routes[int(hop)] = [parts[j].core, int(rc)]
        hop = rc
    routes[int(hop)] = [p.core for p in parts[len(relays):]]
    assignment = {layers[i].name: int(c) for i, c in pre_got.items()}
    assignment[last.name] = parts[0].core
    return FitReport(True, assignment, [], list(layers), parts=tuple(parts), relays=tuple(int(c) for c in relays),
                     routes=routes)


def most_places(pre: list[LayerSpec], channels: int, cores=SPECK2F_CORES) -> tuple[int, int]:
    """The most places one chip holds after the layers ``pre`` (each on its own core) for
    a place layer reading ``channels`` inputs, split if need be: (places, place cores)."""
    best, used = 0, 0
    got = _match(pre, cores, list(range(len(cores))))
    if got is not None:
        rest = [i for i in range(len(cores)) if i not in got.values()]
        one = max((place_capacity(channels, cores[i]) for i in rest), default=0)
        if one:
            best, used = one, 1
    if pre:
        for parts, _, _, cap in _split_plans(pre, channels, cores, None):
            if cap > best:
                best, used = cap, len(parts)
    return best, used


def check_fit(layers: list[LayerSpec], cores=SPECK2F_CORES, split: bool = True) -> FitReport:
    """Assign each layer to its own core (a matching, by backtracking) or say why not.

    When the layers do not fit one core each and ``split``, the place layer (the last) is
    split over several cores (:func:`split_fit`); an unsplit fit is always preferred.

    A layer that fits no core at all is named with the memory that is over and the limit;
    if every layer fits somewhere but they cannot all be placed at once, that is said too.
    """
    problems = []
    if len(layers) > len(cores):
        problems.append(f"{len(layers)} layers but only {len(cores)} cores")
    options = []
    for l in layers:
        ok = [i for i, (km, nm) in enumerate(cores)
              if l.kernel_memory <= km and l.neuron_memory <= nm and l.f <= CORE_FEATURES]
        options.append(ok)
        if not ok:
            kmax = max(km for km, _ in cores)
            nmax = max(nm for _, nm in cores)
            why = []
            if l.f > CORE_FEATURES:
                why.append(f"{l.f} output channels exceed a core's {CORE_FEATURES}")
            if l.kernel_memory > kmax:
                why.append(
                    f"kernel memory {l.kernel_memory} = {l.c} x 2^({_clog2(l.kx * l.ky)}+{_clog2(l.f)}) "
                    f"exceeds the largest core kernel memory {kmax}"
                )
            if l.neuron_memory > nmax:
                why.append(f"neuron memory {l.neuron_memory} exceeds the largest core neuron memory {nmax}")
            if not why:
                why.append(
                    f"no single core has both {l.kernel_memory} kernel and {l.neuron_memory} neuron words"
                )
            problems.append(f"layer '{l.name}' ({l.c}x{l.kx}x{l.ky} -> {l.f}): " + "; ".join(why))
    assignment: dict[str, int] = {}
    if not problems:
        order = sorted(range(len(layers)), key=lambda i: len(options[i]))
        used: set[int] = set()

        def place(k: int) -> bool:
            if k == len(order):
                return True
            i = order[k]
            for core in options[i]:
                if core not in used:
                    used.add(core)
                    assignment[layers[i].name] = core
                    if place(k + 1):
                        return True
                    used.discard(core)
                    del assignment[layers[i].name]
            return False

        if not place(0):
            problems.append("every layer fits some core, but not all at once (too few suitable cores)")
    if problems and split and 2 <= len(layers) <= len(cores) and not any(
            p.startswith(f"layer '{l.name}'") for l in layers[:-1] for p in problems):
        rep = split_fit(layers, cores)
        if rep is not None:
            return rep
        last = layers[-1]
        most, n = most_places(list(layers[:-1]), last.c, cores)
        problems.append(f"split over cores, the place layer '{last.name}' holds at most {most} places "
                        f"({n} cores, with relays), not {last.f}")
    return FitReport(fits=not problems, cores=dict(assignment) if not problems else {}, problems=problems, layers=layers)


def chain_layer_specs(chip: ChipNetwork, preprocessing=None) -> list[LayerSpec]:
    """The chip network's layers as Speck cores see them, one :class:`LayerSpec` per
    :class:`ChipLayer` (same names), after the optional selection convolution: the first
    layer's kernel covers the input grid, every later one is a 1x1 convolution over the
    previous layer's channels."""
    shape, sel = _grid_and_selection(preprocessing)
    inputs = chip.shape[0]
    if shape is None:
        side = int(round(np.sqrt(inputs)))
        shape = (side, side) if side * side == inputs else (inputs, 1)
    w, h = shape
    specs = []
    if sel is not None:
        specs.append(LayerSpec("selection", 1, sel[2], sel[2], 1, w, h))
    for j, l in enumerate(chip.layers):
        if j == 0:
            specs.append(LayerSpec(l.name, 1, w, h, int(l.w.shape[0])))
        else:
            specs.append(LayerSpec(l.name, int(l.w.shape[1]), 1, 1, int(l.w.shape[0])))
    return specs


def check_chip_fit(chip: ChipNetwork, preprocessing=None) -> FitReport:
    """Fits-on-chip check for any chip network: every layer of its chain on its own core."""
    return check_fit(chain_layer_specs(chip, preprocessing))


def check_network_fit(inputs: int, features: int, places: int, preprocessing=None, split: bool = True) -> FitReport:
    """Fits-on-chip check for a LENS network with the map's preprocessing."""
    return check_fit(lens_layers(inputs, features, places, *_grid_and_selection(preprocessing)), split=split)


def _grid_and_selection(preprocessing) -> tuple[tuple[int, int] | None, tuple[int, int, int] | None]:
    """The network input grid (w, h) and the on-chip selection convolution (roi w, roi h,
    stride) a map's preprocessing implies; (None, None) without preprocessing."""
    if preprocessing is None:
        return None, None
    sel = None
    if preprocessing.stride > 1:
        rw, rh = preprocessing.roi_size
        sel = (rw, rh, preprocessing.stride)
    return preprocessing.input_shape, sel


def run_events(chip: ChipNetwork, t: np.ndarray, idx: np.ndarray, n_bins: int, bin_us: int = 1_000_000,
               step_us: int = 20_000, chunk_bins: int = 16) -> np.ndarray:
    """Drive a fresh :class:`SoftSpeck` with input events; output counts per bin (n_bins, P).

    The event path counterpart of :func:`run_frames`: state carries across bins, as in the
    daemon. Events are fed a few bins at a time to bound memory.
    """
    sp = SoftSpeck(chip, step_us=step_us)
    out = np.zeros((n_bins, chip.shape[2]), np.int32)  # shape[2]: places
    t = np.asarray(t, dtype=np.int64)
    for b0 in range(0, n_bins, chunk_bins):
        a, b = np.searchsorted(t, [b0 * bin_us, (b0 + chunk_bins) * bin_us])
        spikes = sp.feed(t[a:b], idx[a:b])
        n = min(chunk_bins, n_bins - b0)
        out[b0 : b0 + n] = count_spikes(spikes, chip.shape[2], b0 * bin_us, bin_us, n)
    return out


def max_features(inputs: int, places: int, preprocessing=None, cap: int = 200) -> int:
    """The most feature neurons (up to ``cap``) with which the network still fits Speck2f.

    More features carry more of the input to the place layer (on the synthetic route,
    200 instead of 63 features doubles single-bin Recall@1), but the place layer's kernel
    memory grows as features x 2^ceil(log2 places): 641 places allow 64, 256 allow 256.
    The cap keeps training time and chip spike traffic modest.
    """
    best = 0
    # one place core where that can be, as before splits: a split buys places, not features
    # (keeps the maps train makes as they were); split only when one core cannot hold them
    for split in (False, True):
        for f in range(1, cap + 1):
            if check_network_fit(inputs, f, places, preprocessing, split=split).fits:
                best = f
        if best:
            break
    if best == 0:
        raise ValueError(f"no feature count fits Speck2f for {inputs} inputs and {places} places")
    return best
