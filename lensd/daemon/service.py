"""``lensd run``: the daemon. Owns the device, localises once per bin, tells the world.

Three kinds of thread, each with one job:

- the **loop** (the caller of :meth:`Daemon.run`): reads spikes from the device, closes
  every bin whose end the device watermark has passed (:class:`~lensd.daemon.localiser.Localiser`
  -> an estimate -> the place message), swaps in a prepared map between two bins,
  publishes power and status on their periods. Nothing it does waits on the network or
  on a file.
- the **map loader** (:class:`MapLoader`): polls the map directory, reads candidate files
  (regular files only, with a bound, never blocking on a FIFO), parses and validates
  them, and hands the loop either a ready :class:`~lensd.daemon.localiser.LoadedMap` or a
  refusal with its reason. Every file that appears is loaded or rejected with an event.
- zenoh's threads: they only hand work to the loader through bounded queues (map loads)
  or read state the loop publishes by single assignments (status, the loaded map).
"""
from __future__ import annotations

import contextlib
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import structlog

from lensd import __version__
from lensd.bus import protocol
from lensd.config import Config, ConfigError, load_config
from lensd.daemon import sdnotify
from lensd.daemon.localiser import LoadedMap, Localiser, with_matcher_settings
from lensd.daemon.maps import MapCandidate, MapLoader, MapWatcher, Outcome
from lensd.daemon.output import Output
from lensd.devices import Device, DeviceError, open_device
from lensd.errors import DataError, LensdError, describe

log = structlog.get_logger("lensd.daemon")

#: searches that check the segment in use (over every kept bin) rather than find one: the
#: seams are followed meanwhile, and the robot moves only if the place found lies outside
#: the segment in use ("confirm": after each start or lost search; "verify": periodically)
CHECKS = ("confirm", "verify")

#: how long a map/load query waits for the loop to try the map
REMOTE_LOAD_TIMEOUT_S = 10.0


class NoMapError(DataError):
    """Nothing to localise with at start: every map offered was refused, or none was."""


# --- the daemon ---------------------------------------------------------------------------------

#: settings read once at start: the session, the device, logging, and what the daemon
#: declares on the bus or builds as an output (a SIGHUP that changes them says so)
RESTART_SETTINGS = ("zenoh", "device", "log", "ros", "track.enabled", "map.allow_remote_load", "map.allow_teach")


def needs_restart(old: Config, new: Config) -> list[str]:
    """The settings that differ between ``old`` and ``new`` and take effect only on a restart."""
    def get(cfg: Config, dotted: str) -> Any:
        v: Any = cfg
        for part in dotted.split("."):
            v = getattr(v, part, None)
        return v

    return [k for k in RESTART_SETTINGS if get(old, k) != get(new, k)]


class StartCancelled(Exception):
    """Raised by a device factory that a stop request cut short (the first start's demo build)."""


#: what :meth:`Daemon._read_device` returns when the loop is to stop
_STOP = object()


@dataclass
class _Bins:
    """The loop's place in device time: where the open bin starts, the spikes read for it
    so far, and the bin after which the loop stops (None: not stopping)."""

    bin_us: int
    start: int = 0
    buf: list = field(default_factory=list)
    stopping_at: int | None = None

    def restart(self) -> None:
        """A reopened device starts its clock again."""
        self.start, self.buf = 0, []


@dataclass
class _Duties:
    """When the power reading and systemd's watchdog were last done (monotonic seconds)."""

    watchdog_s: float | None
    t_power: float = field(default_factory=time.monotonic)
    t_watchdog: float = field(default_factory=time.monotonic)


def _quietly(what: str, close: Callable[[], object]) -> None:
    try:
        close()
    except Exception as e:  # noqa: BLE001 - shutting down: say it, and go on with the rest
        log.debug("close failed", what=what, error=describe(e, 200))


class Daemon:
    def __init__(self, cfg: Config, config_path: str | None = None, overrides: dict | None = None,
                 device_factory: Callable[[Config], Device] = open_device,
                 outputs: list[Output] | None = None):
        self.cfg = cfg
        self.config_path = config_path
        self.overrides = overrides or {}
        self.device_factory = device_factory
        self.outputs: list[Output] = list(outputs or [])
        for o in self.outputs:  # the loop calls every hook of the interface on each of them
            if not isinstance(o, Output):
                raise TypeError(f"daemon output {o!r} is not a lensd.daemon.output.Output")
        if cfg.track.enabled and not any(o.name == "track" for o in self.outputs):
            from lensd.daemon.pose import PoseOutput

            self.outputs.append(PoseOutput(cfg))
        if cfg.ros.enabled and not any(o.name == "ros" for o in self.outputs):  # after the track: it reads its pose
            from lensd.daemon.rosout import RosOutput

            self.outputs.append(RosOutput.for_daemon(cfg, self.outputs))
        self.stop_requested = threading.Event()
        self.reload_requested = threading.Event()
        self.state = "starting"
        self.counters = dict(bins=0, estimates=0, no_estimates=0, maps_loaded=0, maps_rejected=0, errors=0)
        self.last_error: str | None = None
        self.t_start = time.monotonic()
        self.localiser = Localiser(cfg.matcher)
        self.device: Device | None = None
        self.device_state = "none"  # "ok" | "lost" once a device was opened
        self.bus = None
        self.pub_place = self.pub_power = self.pub_status = self.pub_map_event = None  # _open_bus
        self.token = None  # the bus liveliness token, while on the bus
        self.host_power = None  # set when the bus opens (power.host)
        self.pub_power_host = None
        self.loader = MapLoader(lambda: self.cfg, MapWatcher(Path(cfg.map.dir)))
        self.cpu_device_s = 0.0  # CPU spent inside device.read (the software chip, for sim)
        self.bin_index = 0
        self._rollback: LoadedMap | None = None  # the map before the last swap, until a bin succeeds
        self._swap_wm = -1  # device watermark at the last swap: bins ending by it ran on the old map
        self._pilot = None  # (atlas_id, SeamPilot) of the atlas in use
        self._pending_segment: LoadedMap | None = None  # the segment to swap in before the next bin
        self._pending_warm = None  # (end_us, scores, activity) to fill the pending segment's matcher with
        self._warming: LoadedMap | None = None  # the next segment, held while the Warmer runs
        self._pending_jump = False  # the pending segment comes from a relocalisation, not a seam
        from lensd.daemon.atlas import Relocaliser, Warmer

        self._taps: dict[str, Callable] = {}  # the device's event tap, shared: the teacher, the history
        self.history = None  # lensd.daemon.atlas.EventHistory while an atlas is in use
        self.warmer = Warmer()  # warms the next segment's matcher off the loop thread
        self.relocaliser = Relocaliser(on_progress=lambda st: setattr(self, "_status_dirty", True))
        self._reloc_wanted: str | None = None  # why a relocalisation is due ("start", "lost", CHECKS)
        self._lost_handled = False
        self._last_search_bin = 0  # bin_index when the last search started
        self._search_segment: int | None = None  # the segment in use then
        self._bin_end_us = 0
        self._status_dirty = True
        self._t_status = 0.0
        self._inputs_mark = 0  # device input events counted up to the last closed bin
        self._rate_snap = (self.t_start, 0, 0, 0)  # (time, bins, inputs, spikes) at the last status
        self.teacher = None  # map/teach (lensd/teacher.py), with map.allow_teach
        if cfg.map.allow_teach:
            from lensd.daemon.teacher import Teacher

            self.teacher = Teacher(self)
            self.outputs.append(self.teacher)

    @property
    def loaded(self) -> LoadedMap | None:
        return self.localiser.loaded

    # -- errors and publishing ---------------------------------------------------------

    def _error(self, message: str, **kw: Any) -> None:
        self.counters["errors"] += 1
        self.last_error = message
        log.error(message, **kw)

    def _put_host_power(self) -> None:
        """The host's rails on power/host: a failure is counted, never stops localisation."""
        try:
            hp = self.host_power.read()
            if hp is not None:
                self._safe_put(self.pub_power_host, protocol.power_body(
                    tracks=hp.tracks, source=hp.source, period_s=self.cfg.power.period_s))
        except Exception as e:  # noqa: BLE001 - telemetry must never stop localisation
            self._error(f"host power reading failed: {describe(e, 200)}")

    def _safe_put(self, pub, body) -> None:
        if pub is None:
            return
        try:
            pub.put(body)
        except Exception as e:  # noqa: BLE001 - telemetry must never stop localisation
            self._error(f"publish {pub.name}: {describe(e, 200)}", key=pub.name)

    def _each_output(self, method: str, *args: Any) -> None:
        for out in self.outputs:
            try:
                getattr(out, method)(*args)
            except Exception as e:  # noqa: BLE001 - an output must never stop localisation
                self._error(f"output {out.name}: {type(e).__name__}: {describe(e, 200)}", output=out.name)

    def _publish_map_event(self, event: str, origin: str, map_id: str | None, reason: str | None,
                           swap_ms: float | None, summary: dict | None = None, **extra: Any) -> dict:
        body = protocol.map_event_body(event=event, origin=origin, map_id=map_id, reason=reason, swap_ms=swap_ms,
                                       **({"map": summary} if summary else {}), **extra)
        self._safe_put(getattr(self, "pub_map_event", None), body)
        return body

    def _rates(self) -> dict:
        """Per-second rates over the time since the last status message."""
        st = self.device.stats() if self.device else {}
        now = time.monotonic()
        snap = (now, self.counters["bins"], st.get("input_events", 0), st.get("output_spikes", 0))
        prev = self._rate_snap
        dt = max(now - prev[0], 1e-6)
        self._rate_snap = snap
        return {
            "bins_per_s": (snap[1] - prev[1]) / dt,
            "input_events_per_s": (snap[2] - prev[2]) / dt,
            "output_spikes_per_s": (snap[3] - prev[3]) / dt,
        }

    def device_info(self) -> dict:
        if self.device is None:
            return {"backend": "none", "name": "", "detail": "opening" if self.state == "starting" else "", "state": "none"}
        info = dict(self.device.info())
        info["state"] = self.device_state
        return info

    def status_body(self, rates: dict | None = None) -> dict:
        lm = self.loaded
        return protocol.status_body(
            state=self.state,
            device=self.device_info(),
            map=None if lm is None else dict(lm.summary, loaded_stamp=lm.loaded_stamp),
            rates=rates if rates is not None else self._rates(),
            counters=dict(self.counters),
            last_error=self.last_error,
            uptime_s=time.monotonic() - self.t_start,
            version=__version__,
            cpu={"total_s": time.process_time(), "device_s": self.cpu_device_s},
            bus=self.bus.stats.as_dict() if self.bus is not None else {},
            features={"teach": bool(self.cfg.map.allow_teach), "remote_load": bool(self.cfg.map.allow_remote_load)},
            **({"relocalisation": self.relocaliser.status()} if lm is not None and lm.atlas is not None else {}),
            **self._output_status(),
        )

    def _output_status(self) -> dict[str, Any]:
        out = {}
        for o in self.outputs:
            try:
                st = o.status()
            except Exception:  # noqa: BLE001 - status must go out whatever an output does
                st = None
            if st is not None:
                out[o.name] = st
        return out

    def _publish_status(self) -> None:
        body = self.status_body()
        self._safe_put(getattr(self, "pub_status", None), body)
        self._status_dirty = False
        self._t_status = time.monotonic()
        self._each_output("on_status", body)

    def _set_state(self, state: str) -> None:
        self.state = state
        self._status_dirty = True
        if self.bus is not None:
            self._publish_status()

    def _refuse_a_taken_robot_id(self, b) -> None:
        """A second daemon under one robot id would interleave its messages with the first's
        on the same keys: ask the bus (liveliness) before declaring anything, and refuse."""
        from lensd.bus.session import BusError

        key = b.key(protocol.KEY_ALIVE)
        try:
            taken = b.alive_tokens(key, timeout=1.0)
        except BusError as e:
            log.warning("could not check whether the robot id is taken", robot_id=self.cfg.robot_id, error=describe(e))
            return
        if taken:
            b.close()
            self.bus = None
            raise ConfigError(f"robot id {self.cfg.robot_id!r} is already on the bus ({key} is alive): another lensd "
                              "runs under it; give this one its own (--robot-id, or robot_id in the configuration)",
                              key="robot_id", value=self.cfg.robot_id)

    def _open_bus(self) -> None:
        from lensd.bus.session import Bus, QueryError

        # the largest thing the daemon accepts from the network is a map (when remote loads
        # are on); anything larger is dropped by zenoh's transport before it is buffered
        # (a map, or a teach stop's positions CSV: both up to map.max_bytes)
        biggest = self.cfg.map.max_bytes if (self.cfg.map.allow_remote_load or self.cfg.map.allow_teach) else 0
        self.bus = Bus.open(self.cfg.zenoh, self.cfg.robot_id, max_message_bytes=max(biggest, 1 << 20) + (1 << 16))
        b = self.bus
        self._refuse_a_taken_robot_id(b)
        # express: a place message goes out at once, not batched with what follows
        self.pub_place = b.publisher(protocol.KEY_PLACE, protocol.SCHEMA_PLACE, express=True)
        self.pub_power = b.publisher(protocol.KEY_POWER, protocol.SCHEMA_POWER)
        self.host_power = None  # the host's own rails (a Jetson's INA3221), power.host
        self.pub_power_host = None
        if self.cfg.power.host != "off":
            from lensd.devices.hostpower import open_host_power

            self.host_power, what = open_host_power(self.cfg.power.host_root)
            if self.host_power is None:
                log.info("no host power", reason=what)
            else:
                log.info("host power", rails=what)
                self.pub_power_host = b.publisher(protocol.KEY_POWER_HOST, protocol.SCHEMA_POWER)
        self.pub_status = b.publisher(protocol.KEY_STATUS, protocol.SCHEMA_STATUS, serve_latest=False)
        self.pub_map_event = b.publisher(protocol.KEY_MAP_EVENT, protocol.SCHEMA_MAP)
        self._each_output("on_bus", b)  # outputs declare their own publishers (the pose track)

        def on_status(params, payload):
            # built fresh, but without touching the rate snapshot the published status keeps
            last = self.pub_status.last
            rates = last["rates"] if last else {"bins_per_s": 0.0, "input_events_per_s": 0.0, "output_spikes_per_s": 0.0}
            return b.encode(protocol.SCHEMA_STATUS, self.status_body(rates=rates), seq=max(self.pub_status.next_seq - 1, 0))

        def on_map(params, payload):
            lm = self.loaded  # one read: this map or the next, never a mix
            if lm is None:
                raise QueryError("no map loaded")
            if protocol.wants_map_bytes(params):
                return lm.data, protocol.OCTET_STREAM
            return b.encode(protocol.SCHEMA_MAPINFO, lm.info)

        def on_map_load(params, payload):
            if not payload:
                raise QueryError("map/load needs the .lensmap bytes as the query payload")
            reply: queue.Queue = queue.Queue(maxsize=1)
            if not self.loader.offer_remote(bytes(payload), reply):
                raise QueryError("busy: map loads are already pending", error="busy")
            try:
                body = reply.get(timeout=REMOTE_LOAD_TIMEOUT_S)
            except queue.Empty:
                raise QueryError(f"the daemon did not try the map within {REMOTE_LOAD_TIMEOUT_S:g} s") from None
            return b.encode(protocol.SCHEMA_MAP, body)

        b.queryable(protocol.KEY_STATUS, on_status)
        b.queryable(protocol.KEY_MAP, on_map)
        if self.cfg.map.allow_remote_load:
            b.queryable(protocol.KEY_MAP_LOAD, on_map_load, max_payload=self.cfg.map.max_bytes)
        self.token = b.liveliness_token()

    # -- maps ------------------------------------------------------------------------------

    def _reject(self, cand: MapCandidate, reason: str) -> None:
        self.counters["maps_rejected"] += 1
        self.last_error = f"map rejected ({cand.origin}): {reason}"
        log.warning("map rejected", origin=cand.origin, reason=reason)
        body = self._publish_map_event("rejected", cand.origin, None, reason, None)
        if cand.reply is not None:
            cand.reply.put(body)
        self._status_dirty = True

    def _apply(self, out: Outcome) -> bool:
        """Swap in a prepared map (on the loop thread, between two bins) or report why not."""
        cand = out.candidate
        if out.loaded is None:
            self._reject(cand, out.reason or "unusable")
            return False
        lm = out.loaded
        t0 = time.perf_counter()
        try:
            self.device.load_map(lm.map)  # DeviceMapError if it cannot run it (size, fit)
        except DeviceError as e:
            previous = self.loaded
            if previous is not None:  # a device that refused part-way gets the old map back
                try:
                    self.device.load_map(previous.map)
                except DeviceError:
                    pass
            self._reject(cand, describe(e))
            return False
        previous = self.localiser.swap(lm)
        self._rollback = previous
        ms = (time.perf_counter() - t0) * 1000
        self.counters["maps_loaded"] += 1
        log.info("map loaded", map_id=lm.map_id, origin=cand.origin, shape=list(lm.map.shape), swap_ms=round(ms, 2))
        body = self._publish_map_event("loaded", cand.origin, lm.map_id, None, ms, lm.summary)
        if cand.reply is not None:
            cand.reply.put(body)
        self._status_dirty = True
        self._each_output("on_map", lm)
        self._atlas_loaded(lm)
        return True

    # -- the device's event tap, shared --------------------------------------------------------

    def set_event_tap(self, name: str, tap: Callable | None) -> None:
        """Hand the device's sensor events to ``tap`` under ``name`` (None: stop), beside the
        others (the teacher records, the atlas history keeps the last bins)."""
        taps = dict(self._taps)
        if tap is None:
            taps.pop(name, None)
        else:
            taps[name] = tap
        if taps:
            fns = list(taps.values())

            def fan_out(ev, fns=fns):
                for f in fns:
                    f(ev)

            self.device.set_event_tap(fns[0] if len(fns) == 1 else fan_out)
        elif self._taps:
            self.device.set_event_tap(None)
        self._taps = taps

    def _atlas_loaded(self, lm: LoadedMap) -> None:
        """A map or an atlas came: keep the last bins of events for an atlas, relocalise it."""
        if lm.atlas is None:
            if self.history is not None:
                self.history = None
                try:
                    self.set_event_tap("history", None)
                except DeviceError:
                    pass
            return
        from lensd.daemon.atlas import EventHistory

        a = self.cfg.atlas
        # two sequence windows by default: the first search answers from one, a second one
        # confirms (or corrects) it from both (_relocalisation_step)
        n = a.history_bins or 2 * max(int(s.map.matching.get("sequence_length", 4)) for s in lm.atlas.segments)
        if self.history is None or self.history.bins != n + 1:
            self.history = EventHistory(n + 1, int(round(self.cfg.matcher.bin_s * 1e6)))
            try:
                self.set_event_tap("history", self.history)
            except DeviceError as e:
                self.history = None
                self.relocaliser.state, self.relocaliser.reason = "unavailable", describe(e, 200)
                log.warning("no event history for the atlas: swaps warm up on the chip, no relocalisation",
                            reason=describe(e))
        self._reloc_wanted = "start" if a.relocalise and self.history is not None else None
        self._lost_handled = False
        self._last_search_bin = self.bin_index

    def _roll_back(self, err: BaseException) -> bool:
        """The first bin after a swap failed: put the previous map back. True if done."""
        bad, prev = self.loaded, self._rollback
        self._rollback = None
        if prev is None or bad is None:
            return False
        reason = f"failed in use, rolled back to {prev.map_id}: {type(err).__name__}: {describe(err, 200)}"
        try:
            self.device.load_map(prev.map)
        except DeviceError as e:
            self._error(f"rollback to {prev.map_id} failed: {describe(e, 200)}")
            return False
        self.localiser.swap(prev)
        self.counters["maps_rejected"] += 1
        self.last_error = f"map {bad.map_id} ({bad.origin}) {reason}"
        log.error("map failed in use; rolled back", map_id=bad.map_id, previous=prev.map_id, error=describe(err))
        self._publish_map_event("rejected", bad.origin, bad.map_id, reason, None)
        self._each_output("on_map", prev)
        return True

    def _initial_map(self) -> None:
        cands = []
        if self.cfg.map.file:
            cands.append(MapCandidate(self.cfg.map.file, path=Path(self.cfg.map.file)))
        cands += [MapCandidate(str(p), path=p) for p in self.loader.watcher.prime()]
        for c in cands:
            if self._apply(self.loader.prepare(c)):
                return
        # The demo map only stands in when no map was asked for at all: a robot given a
        # map that turns out bad must not quietly localise on a synthetic route instead.
        if cands:
            raise NoMapError(f"no usable map: {len(cands)} tried ({self.last_error})")
        if self.cfg.map.demo_if_empty and self.device.backend == "sim":
            from lensd.maps import demo

            mp, _ = demo.demo_assets(seed=self.cfg.device.sim.seed)
            if self._apply(self.loader.prepare(MapCandidate("demo", path=mp))):
                return
        raise NoMapError(f"no usable map: none given, none in {self.cfg.map.dir}"
                         + ("" if self.cfg.map.demo_if_empty else ", and map.demo_if_empty is off"))

    # -- the loop ---------------------------------------------------------------------------

    def _close_bin(self, spikes: np.ndarray, t0: int, bin_us: int) -> None:
        closed = time.monotonic()  # the moment the bin is known complete
        n_in = self.device.stats().get("input_events", 0)
        bin_inputs = max(n_in - self._inputs_mark, 0)  # up to the watermark: ~ this bin
        self._inputs_mark = n_in
        lm = self.loaded
        self._bin_end_us = int(t0 + bin_us)
        est = self.localiser.close_bin(spikes, t0, bin_us, bin_index=self.bin_index, input_events=bin_inputs)
        self.counters["bins"] += 1
        self.counters["no_estimates" if est.status == "no_estimate" else "estimates"] += 1
        if t0 + bin_us > self._swap_wm:
            # the map works: no way back needed. Not for a bin the device had already run on
            # the old map when the swap came (a device behind, e.g. a slow CPU, hands out
            # several bins per read): its spikes were dropped, so it says nothing of this map.
            self._rollback = None
        self._safe_put(self.pub_place, est.body(closed_mono=closed, latency_ms=(time.monotonic() - closed) * 1000.0))
        self._each_output("on_estimate", est, lm)
        if lm is not None and lm.atlas is not None:
            self._atlas_step(est, lm)

    # -- atlases: the segment the robot is on stays on the chip ---------------------------

    def along_route(self, est) -> float | None:
        """The atlas-wide along-route position, in places: the pose track's while it tracks,
        else this bin's own estimate (None when there is neither)."""
        for o in self.outputs:
            pose = getattr(o, "last", None)
            if o.name == "track" and pose is not None and getattr(pose, "status", None) == "tracking":
                place = getattr(pose, "place", None)
                if place is not None:
                    return float(place)
        return None if est.atlas_place is None else float(est.atlas_place)

    def _atlas_step(self, est, lm: LoadedMap) -> None:
        """Prepare the neighbour segment the robot approaches; swap once past the seam."""
        from lensd.maps.atlas import SeamPilot

        atlas = lm.atlas
        if self._pilot is None or self._pilot[0] != atlas.atlas_id:
            self._pilot = (atlas.atlas_id, SeamPilot(atlas))
            self.loader.forget_segments(atlas.atlas_id)
        pilot = self._pilot[1]
        if self._relocalisation_step(lm):
            return
        rl = self.relocaliser
        if self._reloc_wanted not in (None, *CHECKS) or (rl.busy and rl.reason not in CHECKS):
            return  # where the robot is comes from the search: no seam is followed meanwhile
        pos = self.along_route(est)
        if pos is None:
            return
        nb = pilot.ahead(lm.segment, pos)
        if nb is not None:
            self.loader.offer_segment(atlas, nb, lm.origin)
        target = pilot.target(lm.segment, pos)
        w, self._warming = self._warming, None
        if target == lm.segment:
            self.warmer.cancel()  # turned back before the seam: the warming is of no use
            return
        if w is not None and w.atlas.atlas_id == atlas.atlas_id and w.segment == target:
            ready = w
        else:
            self.warmer.cancel()
            ready = self.loader.take_segment(atlas.atlas_id, target)
        if ready is None:  # not prepared yet: ask, and try again next bin (still inside the overlap)
            self.loader.offer_segment(atlas, target, lm.origin)
            self.counters["segment_waits"] = self.counters.get("segment_waits", 0) + 1
            return
        if not self._warmed(ready):  # warming off the loop: swap at a later bin, still inside the overlap
            self._warming = ready
            return
        self._pending_segment = ready

    def _warmed(self, ready: LoadedMap) -> bool:
        """Whether ``ready`` may be swapped in now: its warming (``atlas.warm_swaps``) ran on
        the Warmer's thread and is done, or there is nothing to warm it with. Starts the
        warming the first time it is asked."""
        hist, L = self.history, ready.matcher.length
        if not self.cfg.atlas.warm_swaps or hist is None:
            return True
        key = (ready.atlas.atlas_id, ready.segment)
        got = self.warmer.take(key)
        if got is not None:
            self._pending_warm = got
            return True
        if not self.warmer.pending(key):
            if not hist.covers(self._bin_end_us, L):
                return True  # too few kept bins yet: the segment warms up on the chip
            self.warmer.start(key, ready.map, hist, self._bin_end_us, L)
        self.counters["warm_waits"] = self.counters.get("warm_waits", 0) + 1
        return False

    def _track_lost_s(self) -> float | None:
        for o in self.outputs:
            pose = getattr(o, "last", None)
            if o.name == "track" and pose is not None:
                return (pose.since_fix_s or 0.0) if pose.status == "lost" else None
        return None

    def _relocalisation_step(self, lm: LoadedMap) -> bool:
        """Start a search when one is due (at start: no position known; the track lost for
        ``atlas.relocalise_after_s``; a check of the segment in use, :data:`CHECKS`), take
        its outcome when done. True: a swap is pending."""
        a, rl, hist = self.cfg.atlas, self.relocaliser, self.history
        if not a.relocalise or hist is None:
            return False
        lost = self._track_lost_s()
        if lost is None:
            self._lost_handled = False
        elif lost >= a.relocalise_after_s and not self._lost_handled and self._reloc_wanted is None:
            self._reloc_wanted, self._lost_handled = "lost", True
        full = hist.bins - 1
        L = max(int(s.map.matching.get("sequence_length", 4)) for s in lm.atlas.segments)
        if (a.verify and self._reloc_wanted is None and not rl.busy and lost is None
                and self.bin_index - self._last_search_bin >= full
                and time.monotonic() - rl.t_done >= rl.last_cpu_s / a.verify_cpu_share):
            # every span of the kept bins without another search: is the segment in use
            # still the one the bins come from? (a track can follow a look-alike segment
            # without ever being lost, e.g. where a closed route runs past the atlas's end)
            self._reloc_wanted = "verify"
        # a search answers from one sequence window as soon as the kept bins hold it; a
        # second search over every kept bin (a longer sequence, more evidence against a
        # look-alike segment) confirms it or moves the robot to the segment it finds
        n, length = (full, full) if self._reloc_wanted in CHECKS else (min(L, full), min(L, full))
        if self._reloc_wanted and not rl.busy and hist.covers(self._bin_end_us, n):
            rl.start(lm.atlas, hist, self._bin_end_us, n, length, a.cpu_budget_s, self._reloc_wanted)
            (log.debug if self._reloc_wanted == "verify" else log.info)(
                "relocalising", why=self._reloc_wanted, bins=n, segments=len(lm.atlas.segments))
            self._reloc_wanted = None
            self._last_search_bin = self.bin_index
            self._search_segment = lm.segment
            self._status_dirty = True
        got = rl.take()
        if got is None:
            return False
        res, atlas, scores, end_us = got
        self._status_dirty = True
        if rl.reason not in CHECKS and full > n:
            self._reloc_wanted = "confirm"
        moves = atlas.atlas_id == lm.atlas.atlas_id and res.segment is not None and res.segment != lm.segment
        if moves and rl.reason in CHECKS and (self._search_segment != lm.segment
                                               or self.bin_index - self._last_search_bin > full):
            moves = False  # stale: the seams went on, or the robot is more than the kept bins further on
        if moves and rl.reason in CHECKS:
            seg, wide = lm.atlas.segments[lm.segment], atlas.segments[res.segment].first + (res.place or 0)
            moves = not (seg.first <= wide < seg.stop)  # else: the segment in use holds the place found
            here = res.scores.get(lm.segment)
            if moves and here is not None:
                # the sequence scores are means over the searched bins of single-bin scores
                # standardised per bin: one standard error of such a mean, 1 / sqrt(bins), is
                # the least lead that is not the noise of one window (a window where every
                # segment explains the bins about as well moves nothing)
                moves = res.score - here >= 1.0 / max(int(rl.progress.get("bins", 1)), 1) ** 0.5
        if rl.reason != "verify" or moves:  # a check that changes nothing is in the status only
            self._publish_map_event("relocalised", lm.origin, lm.map_id, None, None, lm.summary,
                                    relocalisation=rl.status())
        if not moves:
            return False
        from lensd.daemon.localiser import prepare_segment

        cfg = self.cfg
        new = self.loader.take_segment(atlas.atlas_id, res.segment) or prepare_segment(
            atlas, res.segment, lm.origin, cfg.matcher, max_bytes=cfg.map.max_bytes)
        self.warmer.cancel()
        self._warming = None
        self._pending_segment, self._pending_jump = new, True
        self._pending_warm = None if scores is None else (end_us, *scores)
        return True

    def _warm(self, new: LoadedMap) -> None:
        """Fill the new segment's matcher with the last L bins run on the host, so it answers
        from its first bin on the chip (``atlas.warm_swaps``): the Warmer's (or a
        relocalisation's) scores, caught up here with the bins closed since; when those are
        older than the window, or there are none, the L bins are run here, on the loop."""
        from lensd.daemon.atlas import catch_up, host_scores

        warm, self._pending_warm = self._pending_warm, None
        hist = self.history
        L = new.matcher.length
        if not (self.cfg.atlas.warm_swaps or warm is not None):
            return
        c0 = time.thread_time()
        got = None
        if warm is not None and hist is not None:
            got = catch_up(new.map, hist, warm, self._bin_end_us, L)
        if got is None and hist is not None and hist.covers(self._bin_end_us, L):
            got = host_scores(new.map, hist.recent(self._bin_end_us, L), self._bin_end_us, L)
            self.counters["warm_on_loop"] = self.counters.get("warm_on_loop", 0) + 1
        if got is None and warm is not None and warm[1] is not None:
            got = warm[1], warm[2]  # a relocalisation's bins, older than the kept ones
        if got is None:
            return
        scores, act = got
        for row, x in zip(scores[-L:], act[-L:]):
            new.matcher.push(row, activity=float(x))
        self.counters["handover_cpu_ms"] = self.counters.get("handover_cpu_ms", 0) + int(round(
            (time.thread_time() - c0) * 1000))
        self.counters["warm_thread_cpu_ms"] = int(round(self.warmer.cpu_s * 1000))

    def _swap_segment(self, new: LoadedMap) -> bool:
        """Put another segment of the atlas in use between two bins; the track goes on."""
        old = self.loaded
        t0 = time.perf_counter()
        try:
            self.device.load_map(new.map)
        except DeviceError as e:
            self._error(f"atlas segment {new.segment}: the device refused it: {describe(e, 200)}")
            try:
                self.device.load_map(old.map)
            except DeviceError:
                pass
            return False
        self.localiser.swap(new)
        self.loader.forget_segments(new.atlas.atlas_id, near=new.segment)
        try:
            self._warm(new)
        except Exception as e:  # noqa: BLE001 - a cold segment still localises, after L bins
            self._error(f"atlas segment {new.segment}: warming its matcher failed: {describe(e, 200)}")
        ms = (time.perf_counter() - t0) * 1000
        self.counters["segment_swaps"] = self.counters.get("segment_swaps", 0) + 1
        log.info("atlas segment swapped", atlas_id=new.atlas.atlas_id, segment=new.segment,
                 previous=None if old is None else old.segment, swap_ms=round(ms, 2))
        self._publish_map_event("segment", new.origin, new.map_id, None, ms, new.summary,
                                previous_segment=None if old is None else old.segment)
        self._status_dirty = True
        self._each_output("on_map", new)
        jump, self._pending_jump = self._pending_jump, False
        if jump:  # relocalised: the robot is elsewhere; the track starts again from the new segment
            for o in self.outputs:
                if hasattr(o, "on_relocalised"):
                    try:
                        o.on_relocalised()
                    except Exception as e:  # noqa: BLE001
                        self._error(f"output {o.name}: {type(e).__name__}: {describe(e, 200)}")
        return True

    def _bin(self, spikes: np.ndarray, t0: int, bin_us: int) -> None:
        """Close one bin; a failure is counted, and right after a swap it rolls the map back."""
        try:
            self._close_bin(spikes, t0, bin_us)
        except Exception as e:  # noqa: BLE001 - one bad bin must not stop the daemon
            self._error(f"bin {self.bin_index}: {type(e).__name__}: {describe(e, 300)}", bin=self.bin_index)
            self._roll_back(e)
        self.bin_index += 1

    def _reload(self) -> None:
        sdnotify.reloading("reloading configuration and maps")
        self._set_state("reloading")
        try:
            cfg = load_config(self.config_path, self.overrides)
            restart = needs_restart(self.cfg, cfg)
            self.cfg = cfg  # matcher, map, power settings now; bus, device, log on restart
            self.localiser.cfg = cfg.matcher
            if self.loaded is not None:  # the matcher settings may have changed
                self.localiser.swap(with_matcher_settings(self.loaded, cfg.matcher))
            log.info("configuration reloaded", path=self.config_path, needs_restart=restart or None)
            self._each_output("on_config", cfg)
        except ConfigError as e:
            self.last_error = f"reload refused: {describe(e)}"
            log.error("configuration reload refused; keeping the old one", error=describe(e))
        self.loader.rescan(Path(self.cfg.map.dir))
        self._set_state("running")
        sdnotify.ready("running")

    def _recover_device(self, err: Exception) -> bool:
        """The device vanished: say so, keep the bus serving, reopen it when it is back.

        Status and queries keep answering (device state ``lost``, ``last_error`` set); no
        place is invented meanwhile. Returns False if a stop was asked for before the
        device came back.
        """
        self.device_state = "lost"
        self._error(f"device lost: {describe(err)}")
        try:
            self.device.close()
        except Exception:  # noqa: BLE001
            pass
        self._publish_status()
        wd = sdnotify.watchdog_interval_s()
        while not self.stop_requested.is_set():
            self.stop_requested.wait(1.0)
            if wd:
                sdnotify.watchdog()  # we are alive and handling it: not a hang
            try:
                dev = self.device_factory(self.cfg)
                dev.load_map(self.loaded.map)
            except LensdError as e:
                self.last_error = f"device lost: {describe(err, 200)}; reopening: {describe(e, 200)}"
                if time.monotonic() - self._t_status >= self.cfg.zenoh.status_period_s:
                    self._publish_status()
                continue
            self.device = dev
            self.device_state = "ok"
            self._inputs_mark = 0
            self.localiser.reset()
            log.info("device back", device=dev.info())
            self.last_error = f"device was lost ({describe(err, 200)}); reopened"
            self._publish_status()
            return True
        return False

    def run(self) -> int:
        cfg = self.cfg
        z = cfg.zenoh
        self._open_bus()  # on the bus, state "starting", before anything slow
        log.info("lensd starting", robot_id=cfg.robot_id, mode=z.mode, listen=list(z.listen) or None,
                 connect=list(z.connect) or None, key_prefix=z.key_prefix, version=__version__)
        self._publish_status()
        try:
            try:
                self.device = self.device_factory(cfg)
            except StartCancelled as e:  # Ctrl-C / SIGTERM while the device was being made (the demo build)
                self._set_state("stopping")
                log.info("stopped", reason=describe(e))
                return 0
            self.device_state = "ok"
            log.info("device open", **self.device.info())
            self._initial_map()
            self.loader.start()
            self._loop()
            self._set_state("stopping")
            log.info("stopped", **self.counters)
            return 0
        finally:
            self.close()

    def _loop(self) -> None:
        """Read the device, close every bin its watermark has passed, swap maps between
        bins, and keep the periodic duties; until asked to stop (after the current bin) or
        the event source ends."""
        bins = _Bins(bin_us=int(round(self.cfg.matcher.bin_s * 1e6)))
        duties = _Duties(watchdog_s=sdnotify.watchdog_interval_s())
        self._set_state("running")
        sdnotify.ready("localising")
        while True:
            read = self._read_device(bins)
            if read is _STOP:
                return  # asked to stop while the device was gone
            if read is None:
                continue  # the device was reopened: its clock starts again
            spikes, wm = read
            if self._close_bins(bins, spikes, wm) or self._stop_now(bins):
                return
            self._periodic(duties)
            self._watch_source_end(bins, wm)

    def _read_device(self, bins: _Bins):
        """``(spikes, watermark)`` of one device read; None when the device was lost and
        reopened (the bins start again); :data:`_STOP` when asked to stop meanwhile."""
        c0 = time.thread_time()  # this thread only: the device runs in it
        try:
            spikes, wm = self.device.read(0.05)
        except DeviceError as e:
            if not self._recover_device(e):
                return _STOP
            bins.restart()
            self._swap_wm = -1
            return None
        self.cpu_device_s += time.thread_time() - c0
        if len(spikes):
            bins.buf.append(spikes)
        return spikes, wm

    def _close_bins(self, bins: _Bins, spikes: np.ndarray, wm: int) -> bool:
        """Close every bin the watermark ``wm`` has passed, swapping in a prepared map
        between two bins; True when the bin the loop was to stop after is closed."""
        while wm >= bins.start + bins.bin_us:
            allsp = np.concatenate(bins.buf) if bins.buf else spikes[:0]
            end = bins.start + bins.bin_us
            self._bin(allsp[allsp["t"] < end], bins.start, bins.bin_us)
            rest = allsp[allsp["t"] >= end]
            bins.buf = [rest] if len(rest) else []
            bins.start = end
            if bins.stopping_at is not None:
                return True
            seg, self._pending_segment = self._pending_segment, None
            if seg is not None and self._swap_segment(seg):  # an atlas segment, between two bins
                bins.buf = []
            try:
                out = self.loader.ready.get_nowait()
            except queue.Empty:
                continue
            if self._apply(out):
                bins.buf = []  # spikes of the old network past the bin: not the new map's
                self._swap_wm = wm
        return False

    def _stop_now(self, bins: _Bins) -> bool:
        """A stop request finishes the current bin first (SIGTERM, Ctrl-C); True when the
        loop is to end now."""
        if bins.stopping_at is not None and bins.start > bins.stopping_at:
            return True
        if self.stop_requested.is_set() and bins.stopping_at is None:
            self._set_state("stopping")
            sdnotify.stopping("finishing the current bin")
            bins.stopping_at = bins.start
            return self.device.finished
        return False

    def _periodic(self, duties: _Duties) -> None:
        """What runs on its own clock between reads: a reload (SIGHUP), the power reading,
        the status message and systemd's watchdog."""
        now = time.monotonic()
        if self.reload_requested.is_set():
            self.reload_requested.clear()
            self._reload()
        if now - duties.t_power >= self.cfg.power.period_s:
            duties.t_power = now
            self._publish_power()
        if self._status_dirty or now - self._t_status >= self.cfg.zenoh.status_period_s:
            self._publish_status()
        if duties.watchdog_s and now - duties.t_watchdog >= duties.watchdog_s:
            duties.t_watchdog = now
            sdnotify.watchdog()

    def _publish_power(self) -> None:
        if self.host_power is not None:  # the host's rails (power/host), whatever the chip's reading does
            self._put_host_power()
        try:
            pw = self.device.power()
        except DeviceError as e:
            self._error(f"power reading failed: {describe(e, 200)}")
            return
        if pw is not None:
            self._safe_put(self.pub_power, protocol.power_body(
                tracks=pw.tracks, source=pw.source, period_s=self.cfg.power.period_s))

    def _watch_source_end(self, bins: _Bins, wm: int) -> None:
        """A finished recording (no ``--loop``): close the last partial bin, then stop."""
        if self.device.finished and self.loader.ready.empty() and bins.stopping_at is None:
            if wm < bins.start + bins.bin_us:
                log.info("the event source has ended (no --loop): stopping", bins=self.counters["bins"])
                self.stop_requested.set()
                bins.stopping_at = bins.start - 1

    def close(self) -> None:
        """Stop the loader, close the outputs, the bus and the device (in that order), each
        even if another failed: a close that fails is a debug line, never an exception."""
        with contextlib.ExitStack() as stack:  # callbacks run last pushed first
            if self.device is not None:
                stack.callback(_quietly, "device", self.device.close)
            if self.bus is not None:
                stack.callback(_quietly, "bus", self.bus.close)
                self.bus = None
            for out in reversed(self.outputs):
                stack.callback(_quietly, f"output {out.name}", out.close)
            stack.callback(_quietly, "map loader", self.loader.stop)
            stack.callback(_quietly, "warming thread", self.warmer.close)
            stack.callback(_quietly, "relocalisation thread", self.relocaliser.close)
