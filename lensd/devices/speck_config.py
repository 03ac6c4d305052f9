"""The Speck2f configuration of a place map, as plain Python data with samna's field names.

Pure: a :class:`~lensd.io.mapfile.PlaceMap` in, a dict out; no samna, no I/O. The samna
adapter (:mod:`lensd.devices.speck`) copies the ``dvs_layer``, ``dvs_filter`` and
``cnn_layers`` parts onto a ``samna.speck2f.configuration.SpeckConfiguration`` field by
field (:func:`apply_to`), so what ``lensd map chip-config`` prints is exactly what goes to
the chip. The ``lensd`` part holds what is not a configuration field (map id, the slow
clock the board needs, which core is the place layer, notes).

How a LENS network becomes chip layers (the same numbers the software Speck uses):

- the DVS layer takes the map's region of interest (``origin``; ``cut`` inclusive) with
  both polarities merged into one channel;
- a stride > 1 adds the *selection* core: a k x k convolution with stride k on one channel
  whose only non-zero weight (1) sits at the map's ``pixel``, threshold 1, so every event
  on a selected pixel is one spike on the input grid (what :class:`lensd.core.frontend.FrontEnd`
  does in software);
- each dense layer of ``m.chip.layers``: the first, on a k x k input grid, is a k x k
  convolution on one channel (output 1 x 1 x features); every later one, on a 1-D input,
  is a 1 x 1 convolution on c channels;
- cores come from the fits-on-chip check (:func:`lensd.core.chip.check_chip_fit`), so
  ``lensd map check`` and the chip agree; the place layer alone is monitored.

Where ``../shared/docs/speck2f-samna-ros2.md`` marks a fact as uncertain, the choice sits
in one constant or one small function below, with the tag it rests on.
"""
from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from lensd.core.chip import ChipLayer, check_chip_fit
from lensd.devices.base import DeviceMapError

if TYPE_CHECKING:
    from lensd.io.mapfile import PlaceMap

#: the Speck2f: 9 cores, a 128 x 128 sensor [DOC overview.md]
N_CORES = 9
SENSOR = (128, 128)
MAX_KERNEL = 16  # kernels up to 16 x 16, square [DOC overview.md; SRC convert_linear_to_conv]
STRIDES = (1, 2, 4, 8)
MAX_FEATURES = 1024
#: samna's id of the DVS pre-processing layer in Spike.layer [SRC monitor, layer == 13]
DVS_LAYER_ID = 13

#: Weight layout in ``cnn_layers[i].weights``: [out][in_channel][x][y]. [SRC sinabs
#: chips/dynapcnn.py: ``weights.transpose(2, 3)`` "to match samna convention" turns
#: torch's [f][c][y][x] into [f][c][x][y]]. If a devkit shows the kernel transposed, set
#: this to "yx": nothing else changes.
KERNEL_ORDER = "xy"

#: The slow clock LENS runs the hot-pixel filter on [3P LENS run_speck.py: 10 Hz].
FILTER_SLOW_CLOCK_HZ = 10.0


class ChipConfigError(DeviceMapError):
    """The map cannot be expressed as a Speck2f configuration (the reason says why)."""


# --- the uncertain facts, one function each -------------------------------------------------

def threshold_low(vmin: int) -> int:
    """``threshold_low`` for a layer whose membrane state is floored at ``vmin``.

    [SRC sinabs chips/dynapcnn.py] writes the IAF layer's ``min_v_mem`` (default -2^15) here:
    the lower bound of the state, as the software Speck's ``vmin``. [UNC] whether the chip
    clamps at it (as sinabs models) or resets to it; check on a devkit with ``lensd chip-check``.
    """
    return int(vmin)


def leak_biases(leak: int, features: int) -> tuple[list[int], bool]:
    """(``biases``, ``leak_enable``) for a layer that leaks ``leak`` per slow-clock tick.

    [DOC leak_neuron.ipynb] the bias is added once per slow-clock tick and
    [SRC dynapcnn.py] ``leak_enable`` is True exactly when a bias is non-zero. [UNC] the
    software Speck only takes leak from positive states (decay towards zero); a chip bias
    also pushes negative states down, to ``threshold_low``.
    """
    b = [-int(leak)] * features
    return b, bool(leak)


def hot_pixel_threshold(hot_pixel_hz: float, slow_clock_hz: float) -> int:
    """``dvs_filter.threshold`` for muting pixels above ``hot_pixel_hz`` events per second.

    [UNC] samna documents the field, not its unit. Read here as events per pixel per
    slow-clock period (LENS's 5 at 10 Hz would then be 50 Hz); check on a devkit.
    """
    return max(1, int(math.ceil(hot_pixel_hz / slow_clock_hz)))


def slow_clock_hz(m: "PlaceMap", tick_us: int = 1000) -> float | None:
    """The board's slow clock the map needs, or None: leak ticks at the software Speck's
    tick (1 kHz) [DOC leak_neuron.ipynb], else the hot-pixel filter's 10 Hz [3P LENS]."""
    if any(int(l.leak) for l in m.chip.layers):
        return 1e6 / tick_us
    if m.preprocessing.hot_pixel_hz:
        return FILTER_SLOW_CLOCK_HZ
    return None


def behaviour_notes(m: "PlaceMap") -> list[str]:
    """Where the chip may not do what the software Speck does, for this map [UNC]: said in
    the configuration's notes, measured by ``lensd chip-check``."""
    out = []
    for layer in m.chip.layers:
        if not np.size(layer.w) or not np.size(layer.thr):
            continue
        w, thr = int(np.abs(np.asarray(layer.w, np.int64)).max()), int(np.asarray(layer.thr).min())
        if w > thr:
            # [DOC sinabs dangers.md] MultiSpike (several spikes at once, as the software Speck)
            # matched the chip best "empirically"; not documented as the chip's rule [UNC]
            out.append(f"layer '{layer.name}': one input can carry a neuron past more than one threshold "
                       f"(largest |weight| {w} > threshold {thr}); the software Speck then fires several spikes at "
                       "once, as sinabs finds the chip does; lensd chip-check measures it")
    if m.preprocessing.hot_pixel_hz:
        out.append("the chip's hot-pixel filter is its own (dvs_filter), not the software Speck's running rate")
    return out


def kernel_from_dense(w: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Dense weights (out, W*H) on a (W, H) grid, input index y*W + x (as
    :class:`lensd.core.frontend.FrontEnd` numbers inputs) -> a kernel (out, 1, kx, ky) in
    :data:`KERNEL_ORDER`."""
    gw, gh = grid
    k = np.asarray(w).reshape(len(w), gh, gw)  # [out][y][x]
    k = k.transpose(0, 2, 1) if KERNEL_ORDER == "xy" else k
    return k[:, None]


def dense_from_kernel(k: np.ndarray) -> np.ndarray:
    """Inverse of :func:`kernel_from_dense` for one input channel: (out, W*H)."""
    k = np.asarray(k)[:, 0]
    k = k.transpose(0, 2, 1) if KERNEL_ORDER == "xy" else k  # back to [out][y][x]
    return k.reshape(len(k), -1)


def _nested(a: np.ndarray) -> list:
    return np.asarray(a, dtype=np.int64).tolist()


def _xy(x: int, y: int) -> dict[str, int]:
    return {"x": int(x), "y": int(y)}


def _shape(x: int, y: int, f: int) -> dict[str, Any]:
    return {"size": _xy(x, y), "feature_count": int(f)}


def _destinations(target: int | None) -> list[dict[str, Any]]:
    """Two destinations per core [SRC dynapcnn.py]: the next core, or none."""
    first = {"layer": int(target), "enable": True, "pooling": 1} if target is not None else {
        "layer": 0, "enable": False, "pooling": 1}
    return [first, {"layer": 0, "enable": False, "pooling": 1}]


def _uniform_threshold(layer: ChipLayer) -> int:
    thr = np.asarray(layer.thr)
    if thr.size == 0:
        raise ChipConfigError(f"layer '{layer.name}' has no neurons")
    lo, hi = int(thr.min()), int(thr.max())
    if lo != hi:  # threshold_high is one int per core [SRC dynapcnn.py]
        raise ChipConfigError(f"layer '{layer.name}' has per-neuron thresholds {lo}..{hi}; a Speck2f core has one")
    if lo < 1:
        raise ChipConfigError(f"layer '{layer.name}' has threshold {lo}; it must be >= 1")
    return lo


def build_config(m: "PlaceMap", *, pass_sensor_events: bool = True, raw_monitor: bool = False) -> dict[str, Any]:
    """The complete Speck2f configuration of ``m`` (see the module docstring).

    ``pass_sensor_events`` False keeps live sensor events out of the cores (replaying a
    recording through the input node, :mod:`lensd.devices.chip_check`); ``raw_monitor``
    turns on the raw sensor monitor (``DvsEvent`` out, for recording). Raises
    :class:`ChipConfigError` if the map cannot go on the chip.
    """
    pre = m.preprocessing
    layers = list(m.chip.layers)
    notes: list[str] = []
    if tuple(pre.sensor_size) != SENSOR:
        notes.append(f"the map's sensor is {pre.sensor_size[0]}x{pre.sensor_size[1]}, the Speck2f's 128x128: "
                     "on a devkit its region of interest is those pixels of the Speck's own sensor")
    if any(not 0 <= c < s for c, s in zip(pre.roi_cut, SENSOR)):
        raise ChipConfigError(f"the region of interest {pre.roi_origin}..{pre.roi_cut} is outside the 128x128 sensor")
    fit = check_chip_fit(m.chip, pre)
    if not fit.fits:
        raise ChipConfigError("map does not fit on Speck2f: " + "; ".join(fit.problems))
    specs = {s.name: s for s in fit.layers}

    # the chain of cores, input side first: (name, conv dims, kernel, thr, vmin, leak)
    chain: list[dict[str, Any]] = []
    rw, rh = pre.roi_size
    k = int(pre.stride)
    gw, gh = pre.input_shape
    if k > 1:
        if k not in STRIDES or k > MAX_KERNEL:
            raise ChipConfigError(f"stride {k}: the chip's strides are {STRIDES} with kernels up to {MAX_KERNEL}")
        kern = np.zeros((1, 1, k, k), np.int64)
        px, py = pre.pixel
        kern[0, 0, px, py] = 1  # [x][y] of the kernel, as KERNEL_ORDER "xy"
        if KERNEL_ORDER != "xy":
            kern[0, 0] = kern[0, 0].T
        chain.append(dict(name="selection", inp=(rw, rh, 1), out=(gw, gh, 1), kernel=kern, stride=k,
                          thr=1, vmin=-1, leak=0))
    for i, layer in enumerate(layers):
        w = np.asarray(layer.w)
        out_f, in_n = w.shape
        if out_f > MAX_FEATURES:
            raise ChipConfigError(f"layer '{layer.name}' has {out_f} neurons; a core has at most {MAX_FEATURES} features")
        if i == 0:
            if gw * gh != in_n:
                raise ChipConfigError(f"layer '{layer.name}' has {in_n} inputs, the input grid {gw}x{gh}")
            if gw != gh:
                raise ChipConfigError(f"the input grid {gw}x{gh} is not square; Speck2f kernels are")
            if gw > MAX_KERNEL:
                raise ChipConfigError(f"the input grid {gw}x{gh} needs a {gw}x{gw} kernel; the chip's largest is {MAX_KERNEL}")
            kern, inp = kernel_from_dense(w, (gw, gh)), (gw, gh, 1)
        else:
            kern, inp = w[:, :, None, None], (1, 1, in_n)
        chain.append(dict(name=layer.name, inp=inp, out=(1, 1, out_f), kernel=kern, stride=1,
                          thr=_uniform_threshold(layer), vmin=int(layer.vmin), leak=int(layer.leak)))

    cores = []
    for c in chain:
        if c["name"] not in fit.cores:
            raise ChipConfigError(f"the fit check has no core for layer '{c['name']}' (it names {sorted(fit.cores)})")
        s = specs[c["name"]]  # the fit check and this builder must describe the same layer
        kx = c["kernel"].shape[2]
        if (s.c, s.kx, s.f, s.fx, s.fy) != (c["inp"][2], kx, c["out"][2], c["out"][0], c["out"][1]):
            raise ChipConfigError(f"layer '{c['name']}': the fit check's shape {s} differs from the configuration's")
        cores.append(fit.cores[c["name"]])

    notes += behaviour_notes(m)
    slow = slow_clock_hz(m)
    cnn_layers = []
    for j, c in enumerate(chain):
        f = c["out"][2]
        biases, leak_enable = leak_biases(c["leak"], f)
        is_place = j == len(chain) - 1
        cnn_layers.append({
            "core": cores[j],
            "name": c["name"],
            "dimensions": {
                "input_shape": _shape(*c["inp"]),
                "output_shape": _shape(*c["out"]),
                "padding": _xy(0, 0),
                "stride": _xy(c["stride"], c["stride"]),
                "kernel_size": int(c["kernel"].shape[2]),
            },
            "weights": _nested(c["kernel"]),
            "biases": biases,
            "leak_enable": leak_enable,
            "threshold_high": int(c["thr"]),
            "threshold_low": threshold_low(c["vmin"]),
            "return_to_zero": False,  # subtract the threshold, as the software Speck [DOC tips_for_training.md]
            "neurons_initial_value": [[[0] * c["out"][1] for _ in range(c["out"][0])] for _ in range(f)],  # [f][x][y]
            "destinations": _destinations(None if is_place else cores[j + 1]),
            "monitor_enable": is_place,
        })

    hot = pre.hot_pixel_hz
    filt_clock = slow or FILTER_SLOW_CLOCK_HZ
    return {
        "dvs_layer": {
            "merge": True,  # the front end merges polarities: one input channel
            "on_channel": True,
            "off_channel": True,
            "origin": _xy(*pre.roi_origin),
            "cut": _xy(*pre.roi_cut),  # inclusive [SRC dvs_layer.py: cut = origin + size - 1]
            "pooling": _xy(1, 1),
            "mirror": {"x": False, "y": False},
            "mirror_diagonal": False,
            "pass_sensor_events": bool(pass_sensor_events),
            "destinations": [{"layer": cores[0], "enable": True}, {"layer": 0, "enable": False}],
            "monitor_enable": False,
            "raw_monitor_enable": bool(raw_monitor),
        },
        "dvs_filter": {
            "enable": bool(hot),
            "hot_pixel_filter_enable": bool(hot),
            "threshold": hot_pixel_threshold(hot, filt_clock) if hot else 0,
        },
        "cnn_layers": cnn_layers,
        "lensd": {
            "chip": "Speck2f",
            "output_core": cores[-1],
            "layers": {c["name"]: cores[j] for j, c in enumerate(chain)},
            "slow_clock_hz": slow,
            "sensor_size": list(pre.sensor_size),
            "places": int(np.asarray(layers[-1].w).shape[0]),
            "notes": notes,
        },
    }


def to_json(desc: dict[str, Any], *, indent: int | None = None) -> str:
    """The configuration as JSON (samna's field names; ``cnn_layers`` a list with ``core``)."""
    return json.dumps(desc, indent=indent, sort_keys=False)


def summary(desc: dict[str, Any]) -> str:
    """A short human reading of a configuration (no weight values)."""
    d = desc["dvs_layer"]
    lines = [f"dvs_layer: origin ({d['origin']['x']},{d['origin']['y']}) cut ({d['cut']['x']},{d['cut']['y']}) "
             f"merge={d['merge']} pass_sensor_events={d['pass_sensor_events']} -> core {d['destinations'][0]['layer']}"]
    f = desc["dvs_filter"]
    lines.append(f"dvs_filter: hot_pixel_filter_enable={f['hot_pixel_filter_enable']} threshold={f['threshold']}")
    for c in desc["cnn_layers"]:
        dm = c["dimensions"]
        i, o = dm["input_shape"], dm["output_shape"]
        dest = [x["layer"] for x in c["destinations"] if x["enable"]]
        lines.append(
            f"core {c['core']} ({c['name']}): {i['size']['x']}x{i['size']['y']}x{i['feature_count']} -> "
            f"{o['size']['x']}x{o['size']['y']}x{o['feature_count']}, kernel {dm['kernel_size']} stride "
            f"{dm['stride']['x']}, threshold_high {c['threshold_high']} threshold_low {c['threshold_low']}, "
            f"leak {c['leak_enable']}, -> {dest or 'none'}" + (", monitored" if c["monitor_enable"] else ""))
    lz = desc["lensd"]
    lines.append(f"slow clock: {lz['slow_clock_hz'] or 'not needed'}" + "".join(f"\nnote: {n}" for n in lz["notes"]))
    return "\n".join(lines)


# --- copying onto samna's object ------------------------------------------------------------

#: keys of a ``cnn_layers`` entry that are lensd's, not samna's
_NOT_SAMNA = frozenset({"core", "name"})


def _assign(obj: Any, key: str, value: Any) -> None:
    if isinstance(value, dict):
        target = getattr(obj, key)
        for k, v in value.items():
            _assign(target, k, v)
    elif key == "destinations":  # a fixed array of destination objects on samna's side
        seq = getattr(obj, key)
        for j, dst in enumerate(value):
            for k, v in dst.items():
                _assign(seq[j], k, v)
    else:
        setattr(obj, key, value)


def apply_to(samna_cfg: Any, desc: dict[str, Any]) -> Any:
    """Copy the description onto a ``SpeckConfiguration`` (attribute by attribute, nested
    objects by attribute access as sinabs does); returns it."""
    for part in ("dvs_layer", "dvs_filter"):
        _assign(samna_cfg, part, desc[part])
    for layer in desc["cnn_layers"]:
        core = samna_cfg.cnn_layers[layer["core"]]
        for k, v in layer.items():
            if k not in _NOT_SAMNA:
                _assign(core, k, v)
    return samna_cfg


# --- reading a configuration back as a network ---------------------------------------------

def _conv_dense(layer: dict[str, Any]) -> np.ndarray:
    """One core's convolution as a dense matrix (outputs, inputs); index c*(X*Y) + y*X + x."""
    dm = layer["dimensions"]
    ix, iy, ic = dm["input_shape"]["size"]["x"], dm["input_shape"]["size"]["y"], dm["input_shape"]["feature_count"]
    ox, oy, of = dm["output_shape"]["size"]["x"], dm["output_shape"]["size"]["y"], dm["output_shape"]["feature_count"]
    s, p, k = dm["stride"]["x"], dm["padding"]["x"], dm["kernel_size"]
    kern = np.asarray(layer["weights"], dtype=np.int64)  # [f][c][kx][ky] (KERNEL_ORDER)
    if KERNEL_ORDER != "xy":
        kern = kern.transpose(0, 1, 3, 2)
    dense = np.zeros((of * ox * oy, ic * ix * iy), np.int64)
    for f in range(of):
        for yo in range(oy):
            for xo in range(ox):
                row = f * ox * oy + yo * ox + xo
                for c in range(ic):
                    for a in range(k):
                        for b in range(k):
                            x, y = xo * s - p + a, yo * s - p + b
                            if 0 <= x < ix and 0 <= y < iy and kern[f, c, a, b]:
                                dense[row, c * ix * iy + y * ix + x] = kern[f, c, a, b]
    return dense


def read_back(desc: dict[str, Any]) -> tuple[np.ndarray, list[ChipLayer]]:
    """What a configuration computes, read with nothing but convolution arithmetic.

    Returns the sensor lookup table ((height, width) int32 of the first dense layer's input
    index, -1 = dropped) and the dense integer layers after it. Leading cores that only
    relay events (0/1 weights, at most one per input, threshold 1) are folded into the
    lookup table: each event there is exactly one spike on the next core.
    """
    d = desc["dvs_layer"]
    sw, sh = desc["lensd"]["sensor_size"]
    by_core = {c["core"]: c for c in desc["cnn_layers"]}
    ox, oy, cx, cy = d["origin"]["x"], d["origin"]["y"], d["cut"]["x"], d["cut"]["y"]
    px, py = d["pooling"]["x"], d["pooling"]["y"]
    rx = (cx - ox + 1) // px  # pooled ROI width: the next core's row length
    # events leave the DVS layer relative to its origin, pooled: the first core's input is
    # the ROI (sinabs sizes it so [SRC dynapcnn.py, dvs_layer.py]; the reference doc names
    # no other frame)
    ys, xs = np.mgrid[0:sh, 0:sw]
    inside = (xs >= ox) & (xs <= cx) & (ys >= oy) & (ys <= cy)
    lut = np.where(inside, ((ys - oy) // py) * rx + (xs - ox) // px, -1).astype(np.int64)
    core = d["destinations"][0]["layer"]
    layers: list[ChipLayer] = []
    relaying = True
    while True:
        c = by_core[core]
        w = _conv_dense(c)
        thr, vmin = int(c["threshold_high"]), int(c["threshold_low"])
        leak = -int(c["biases"][0]) if c["leak_enable"] else 0
        relay = relaying and thr == 1 and leak == 0 and set(np.unique(w)) <= {0, 1} and (w.sum(axis=0) <= 1).all()
        if relay:
            col_to_row = np.full(w.shape[1] + 1, -1, np.int64)
            rows, cols = np.nonzero(w)
            col_to_row[cols] = rows
            lut = np.where(lut >= 0, col_to_row[lut], -1)
        else:
            relaying = False
            n = c["dimensions"]["output_shape"]["feature_count"]
            layers.append(ChipLayer(c["name"], w.astype(np.int8), np.full(n, thr, np.int16), vmin, leak, 1.0))
        nxt = [x["layer"] for x in c["destinations"] if x["enable"]]
        if not nxt:
            break
        core = nxt[0]
    return lut.astype(np.int32), layers
