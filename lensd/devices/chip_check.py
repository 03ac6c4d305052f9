"""``lensd chip-check``: the same recorded events through the devkit and through the
software Speck, bin by bin. The first thing to run on a new devkit (or a new samna).

The chip gets the events through samna's input node into its DVS layer
(``pass_sensor_events = False``, timestamps against the stop watch); the software Speck is
the ``sim`` device the daemon uses, on the same map. :func:`compare` is pure.
"""
from __future__ import annotations

import itertools
import time
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from lensd.core.chip import count_spikes
from lensd.devices.base import Device, DeviceError
from lensd.errors import UnavailableError

if TYPE_CHECKING:
    from lensd.config import Config
    from lensd.io.mapfile import PlaceMap


def _winner(counts: np.ndarray) -> np.ndarray:
    """Winning place per bin, -1 where the bin has no spike (ties: the lowest index)."""
    w = counts.argmax(axis=1)
    return np.where(counts.sum(axis=1) > 0, w, -1)


def compare(chip: np.ndarray, soft: np.ndarray) -> dict[str, Any]:
    """Per-bin agreement of place spike counts (bins x places) of the chip and the software."""
    chip, soft = np.asarray(chip, np.int64), np.asarray(soft, np.int64)
    if chip.shape != soft.shape:
        raise ValueError(f"count shapes differ: chip {chip.shape}, software {soft.shape}")
    n = len(chip)
    active = (chip.sum(axis=1) > 0) | (soft.sum(axis=1) > 0)
    wc, ws = _winner(chip), _winner(soft)
    l1 = np.abs(chip - soft).sum(axis=1)
    corr = []
    for a, b in zip(chip[active], soft[active]):
        if a.std() > 0 and b.std() > 0:
            corr.append(float(np.corrcoef(a, b)[0, 1]))
    return {
        "bins": int(n),
        "active_bins": int(active.sum()),
        "identical_bins": int((l1 == 0).sum()),
        "count_agreement": float((l1 == 0).mean()) if n else 1.0,
        "winner_agreement": float((wc[active] == ws[active]).mean()) if active.any() else 1.0,
        "mean_abs_diff_per_bin": float(l1.mean()) if n else 0.0,
        "relative_diff": float(l1.sum() / max(soft.sum(), 1)),
        "mean_correlation": float(np.mean(corr)) if corr else None,
        "spikes_chip": int(chip.sum()),
        "spikes_software": int(soft.sum()),
        "winners_chip": wc.tolist(),
        "winners_software": ws.tolist(),
    }


def software_counts(m: "PlaceMap", ev: np.ndarray, n_bins: int) -> np.ndarray:
    """The software Speck (the ``sim`` device) on a recording; counts per bin from its first
    whole second."""
    from lensd.devices.sim import SimDevice, source_from_events

    src = source_from_events(ev, loop=False)
    ticks = itertools.count(0.0, src.duration_us / 1e6)  # a clock that jumps: one read plays it all
    dev = SimDevice(src, clock=lambda: next(ticks))
    dev.load_map(m)
    parts = []
    while not dev.finished:
        s, _ = dev.read(0.0)
        parts.append(s)
    spikes = np.concatenate(parts) if parts else np.zeros(0)
    return count_spikes(spikes, m.shape[2], 0, m.preprocessing.bin_us, n_bins)


def chip_counts(dev: Device, m: "PlaceMap", ev: np.ndarray, n_bins: int, *, lead_us: int = 500_000,
                ahead_us: int = 2_000_000, sleep: Callable[[float], None] = time.sleep) -> np.ndarray:
    """Feed a recording to a devkit opened with ``pass_sensor_events=False`` and count its
    place spikes per bin. Events are written a little ahead of the stop watch (at most
    ``ahead_us``), from ``lead_us`` after now, so none is already past when it arrives."""
    bin_us = m.preprocessing.bin_us
    t_rec0 = (int(ev["t"][0]) // 1_000_000) * 1_000_000 if len(ev) else 0
    start = -(-(dev.now_us() + lead_us) // bin_us) * bin_us  # a whole bin: both sides bin alike
    offset = start - t_rec0  # device time = recording time + offset
    end = start + n_bins * bin_us
    times = ev["t"].astype(np.int64) + offset
    written = 0
    parts = []
    while True:
        now = dev.now_us()
        upto = int(np.searchsorted(times, now + ahead_us))
        if upto > written:
            dev.write_events(ev[written:upto], offset_us=offset)
            written = upto
        s, wm = dev.read(0.05)
        if len(s):
            parts.append(s)
        if wm >= end and written == len(ev):
            break
        if not len(s):
            sleep(0.01)
    spikes = np.concatenate(parts) if parts else np.zeros(0, dtype=[("t", "<i8"), ("place", "<u2")])
    return count_spikes(spikes, m.shape[2], start, bin_us, n_bins)


def run(cfg: "Config", m: "PlaceMap", ev: np.ndarray, *, seconds: float | None = None,
        open_device: Callable[..., Device] | None = None, sleep: Callable[[float], None] = time.sleep) -> dict[str, Any]:
    """The whole check: open the devkit (``device.speck``) for replay, configure ``m``, feed
    ``ev`` (the first ``seconds`` of it), compare with the software Speck. No devkit: a
    :class:`DeviceError` (exit 69) that says so."""
    from lensd.devices.speck import SpeckDevice

    if seconds is not None and len(ev):
        ev = ev[ev["t"] < ev["t"][0] + int(seconds * 1e6)]
    if not len(ev):
        raise DeviceError("the recording has no events")
    bin_us = m.preprocessing.bin_us
    t_rec0 = (int(ev["t"][0]) // 1_000_000) * 1_000_000
    n_bins = int(np.ceil((int(ev["t"][-1]) + 1 - t_rec0) / bin_us))
    opener = open_device or (lambda c: SpeckDevice.open(c, pass_sensor_events=False))
    try:
        dev = opener(cfg)
    except UnavailableError as e:  # no devkit, or no (real) samna
        raise DeviceError(f"chip-check needs a Speck2f devkit and samna: {e}") from None
    try:
        t0 = time.perf_counter()
        dev.load_map(m)
        # what an atlas's segment swap costs on this board: the configuration written again
        # (its bins fall inside a segment overlap; unknown until measured on a devkit)
        reconfigure_ms = [(time.perf_counter() - t0) * 1000.0]
        for _ in range(2):
            t0 = time.perf_counter()
            dev.load_map(m)
            reconfigure_ms.append((time.perf_counter() - t0) * 1000.0)
        chip = chip_counts(dev, m, ev, n_bins, sleep=sleep)
        warnings = list(getattr(dev, "warnings", []))
        late = dev.stats().get("late_spikes", 0)
        info = dev.info()
        notes = list((getattr(dev, "configuration", None) or {}).get("lensd", {}).get("notes", []))
    finally:
        dev.close()
    soft = software_counts(m, ev, n_bins)
    rep = compare(chip, soft)
    if late:
        warnings.append(f"{late} spikes arrived after their bin had closed (raise device.speck.latency_ms)")
    rep.update(map_id=m.map_id, device=info, events=int(len(ev)), bin_us=int(bin_us), warnings=warnings + notes,
               reconfigure_ms=[round(x, 2) for x in reconfigure_ms])
    return rep


def describe(rep: dict[str, Any]) -> str:
    lines = [
        f"chip-check of map {rep.get('map_id')} on {rep.get('device', {}).get('name')} "
        f"({rep.get('device', {}).get('detail')}): {rep['events']} events, {rep['bins']} bins",
        f"winning place agrees in {rep['winner_agreement']:.1%} of {rep['active_bins']} bins with spikes",
        f"place spike counts identical in {rep['identical_bins']} of {rep['bins']} bins; "
        f"mean |chip - software| {rep['mean_abs_diff_per_bin']:.1f} spikes per bin "
        f"({rep['relative_diff']:.1%} of the software's {rep['spikes_software']}); chip {rep['spikes_chip']} spikes",
    ]
    if rep.get("reconfigure_ms"):
        lines.append("reconfiguration (a map or atlas segment written to the chip): "
                     + ", ".join(f"{x:.1f}" for x in rep["reconfigure_ms"]) + " ms")
    if rep.get("mean_correlation") is not None:
        lines.append(f"mean per-bin correlation of place counts {rep['mean_correlation']:.3f}")
    lines += [f"warning: {w}" for w in rep.get("warnings", [])]
    return "\n".join(lines)
