"""``lensd run``: the daemon. Owns the device, localises once per bin, tells the world.

One thread runs the loop: read spikes from the device, close every bin whose end the
device watermark has passed (count -> scores -> online matcher -> place message), swap a
pending map between two bins, publish power and status on their periods. zenoh's threads
only hand work to it through bounded queues (map loads) or read published state (status),
so nothing on the bus can stall localisation, and nothing in localisation blocks the bus.
"""
from __future__ import annotations

import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import structlog

from lensd import __version__, mapfile, pipeline, protocol, sdnotify
from lensd.chip import count_spikes
from lensd.config import EX_CONFIG, Config, ConfigError, load_config
from lensd.devices import Device, DeviceError, open_device
from lensd.matching import OnlineMatcher

log = structlog.get_logger("lensd.daemon")


# --- maps -----------------------------------------------------------------------------

EX_DATAERR = 65  # sysexits.h: the input data (here: every map offered) was unusable


class NoMapError(RuntimeError):
    """Nothing to localise with at start: every map offered was refused, or none was."""


@dataclass
class MapCandidate:
    origin: str  # "file:<path>", "remote", "startup", "demo"
    data: bytes | None = None
    path: Path | None = None
    reply: "queue.Queue | None" = None  # where map/load waits for the outcome


class MapWatcher:
    """Polls the map directory for new or changed ``*.lensmap`` files (no inotify needed).

    A file is offered once per (size, mtime); files are written by rename, so a file seen
    under its final name is complete. Hidden files (``.name.tmp``) are ignored.
    """

    def __init__(self, directory: Path):
        self.directory = directory
        self._seen: dict[Path, tuple[int, int]] = {}

    def prime(self) -> list[Path]:
        """Note everything present now; return it newest first."""
        found = self._scan()
        self._seen.update(found)
        return sorted(found, key=lambda p: found[p][1], reverse=True)

    def _scan(self) -> dict[Path, tuple[int, int]]:
        out = {}
        try:
            entries = list(self.directory.iterdir())
        except OSError:
            return out
        for p in entries:
            if p.suffix != ".lensmap" or p.name.startswith("."):
                continue
            try:
                st = p.stat()
            except OSError:
                continue
            out[p] = (st.st_size, st.st_mtime_ns)
        return out

    def changed(self) -> list[Path]:
        found = self._scan()
        new = [p for p, sig in found.items() if self._seen.get(p) != sig]
        self._seen = found
        return sorted(new, key=lambda p: found[p][1])


class Daemon:
    def __init__(self, cfg: Config, config_path: str | None = None, overrides: dict | None = None,
                 device_factory: Callable[[Config], Device] = open_device):
        self.cfg = cfg
        self.device_factory = device_factory
        self.config_path = config_path
        self.overrides = overrides or {}
        self.stop_requested = threading.Event()
        self.reload_requested = threading.Event()
        self.pending: queue.Queue[MapCandidate] = queue.Queue(maxsize=4)
        self.state = "starting"
        self.counters = dict(bins=0, estimates=0, no_estimates=0, maps_loaded=0, maps_rejected=0, errors=0)
        self.last_error: str | None = None
        self.t_start = time.monotonic()
        self.map: mapfile.PlaceMap | None = None
        self.map_bytes: bytes | None = None
        self.map_summary: dict | None = None
        self.device: Device | None = None
        self.bus = None
        self.cpu_device_s = 0.0  # CPU spent inside device.read (the software chip, for sim)
        self._closed_mono = 0.0
        self._inputs_mark = 0  # device input events counted up to the last closed bin
        self._rate_snap = (self.t_start, 0, 0, 0)  # (time, bins, inputs, spikes) at the last status

    # -- map handling ---------------------------------------------------------------

    def _validate(self, cand: MapCandidate) -> tuple[mapfile.PlaceMap, bytes]:
        data = cand.data
        if data is None:
            p = cand.path
            size = p.stat().st_size
            if size > self.cfg.map.max_bytes:
                raise mapfile.MapError(f"{p}: {size} bytes is over the limit of {self.cfg.map.max_bytes}")
            data = p.read_bytes()
        m = mapfile.loads(data, max_bytes=self.cfg.map.max_bytes)
        return m, data

    def _install(self, cand: MapCandidate) -> bool:
        """Validate and swap in a map; on any failure keep the old one. Returns success."""
        t0 = time.perf_counter()
        where = str(cand.path) if cand.path else cand.origin
        touched = False  # whether the device may hold part of the refused map
        try:
            m, data = self._validate(cand)
            touched = True
            self.device.load_map(m)  # raises DeviceError if it cannot run it (e.g. no fit)
        except (mapfile.MapError, DeviceError, OSError) as e:
            reason = str(e)
            self.counters["maps_rejected"] += 1
            self.last_error = f"map rejected ({where}): {reason}"
            log.warning("map rejected", origin=where, reason=reason)
            self._publish_map_event("rejected", where, None, reason, None)
            if cand.reply is not None:
                cand.reply.put(("rejected", None, reason, None))
            if touched and self.map is not None:  # a device that refused part-way gets the old map back
                try:
                    self.device.load_map(self.map)
                except DeviceError:
                    pass
            return False
        self.map, self.map_bytes = m, data
        self.map_id = m.map_id  # computed from the serialisation: once per map, not per bin
        self.matcher = self._new_matcher(m)
        self.map_summary = protocol.map_summary(map_id=self.map_id, places=m.shape[2], shape=m.shape,
                                                source=m.source, sequence_length=self.matcher.length, origin=where)
        ms = (time.perf_counter() - t0) * 1000
        self.counters["maps_loaded"] += 1
        log.info("map loaded", map_id=self.map_id, origin=where, shape=list(m.shape), swap_ms=round(ms, 2))
        self._publish_map_event("loaded", where, self.map_id, None, ms)
        if cand.reply is not None:
            cand.reply.put(("loaded", self.map_id, None, ms))
        self._status_dirty = True
        return True

    def _new_matcher(self, m: mapfile.PlaceMap) -> OnlineMatcher:
        """The online matcher for ``m``: sequence length from the config, else the map's."""
        length = self.cfg.matcher.sequence_length or int(m.matching.get("sequence_length", 4))
        return OnlineMatcher(m.shape[2], length, top_k=self.cfg.matcher.top_k)

    def _initial_map(self) -> None:
        cands = []
        if self.cfg.map.file:
            cands.append(MapCandidate("startup", path=Path(self.cfg.map.file)))
        d = Path(self.cfg.map.dir)
        self.watcher = MapWatcher(d)
        cands += [MapCandidate("startup", path=p) for p in self.watcher.prime()]
        for c in cands:
            if self._install(c):
                return
        # The demo map only stands in when no map was asked for at all: a robot given a
        # map that turns out bad must not quietly localise on a synthetic route instead.
        if cands:
            raise NoMapError(f"no usable map: {len(cands)} tried ({self.last_error})")
        if self.cfg.map.demo_if_empty and self.device.backend == "sim":
            from lensd import demo

            mp, _ = demo.demo_assets(seed=self.cfg.device.sim.seed)
            if self._install(MapCandidate("demo", path=mp)):
                return
        raise NoMapError(f"no usable map: none given, none in {d}"
                         + ("" if self.cfg.map.demo_if_empty else ", and map.demo_if_empty is off"))

    # -- publishing ------------------------------------------------------------------

    def _publish_map_event(self, event, origin, map_id, reason, swap_ms) -> None:
        if self.bus is not None:
            self._safe_put(self.pub_map_event, protocol.map_event_body(
                event=event, origin=origin, map_id=map_id, reason=reason, swap_ms=swap_ms))

    def _safe_put(self, pub, body) -> None:
        try:
            pub.put(body)
        except Exception as e:  # noqa: BLE001 - telemetry must never stop localisation
            self.counters["errors"] += 1
            self.last_error = f"publish {pub.name}: {e}"
            log.error("publish failed", key=pub.name, error=str(e))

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

    def status_body(self) -> dict:
        return protocol.status_body(
            state=self.state,
            device=self.device.info() if self.device else {"backend": "none", "name": "", "detail": ""},
            map=self.map_summary,
            rates=self._rates(),
            counters=dict(self.counters),
            last_error=self.last_error,
            uptime_s=time.monotonic() - self.t_start,
            version=__version__,
            cpu={"total_s": time.process_time(), "device_s": self.cpu_device_s},
            bus=self.bus.stats.as_dict() if self.bus is not None else {},
        )

    def _publish_status(self) -> None:
        self._safe_put(self.pub_status, self.status_body())
        self._status_dirty = False
        self._t_status = time.monotonic()

    def _open_bus(self) -> None:
        from lensd.bus import Bus, QueryError

        self.bus = Bus.open(self.cfg.zenoh, self.cfg.robot_id)
        b = self.bus
        # express: a place message goes out at once, not batched with what follows
        self.pub_place = b.publisher(protocol.KEY_PLACE, protocol.SCHEMA_PLACE, express=True)
        # the pose track (track.enabled) publishes on .../pose; declared only when it is on
        self.pub_pose = b.publisher(protocol.KEY_POSE, protocol.SCHEMA_POSE) if self.cfg.track.enabled else None
        self.pub_power = b.publisher(protocol.KEY_POWER, protocol.SCHEMA_POWER)
        self.pub_status = b.publisher(protocol.KEY_STATUS, protocol.SCHEMA_STATUS, serve_latest=False)
        self.pub_map_event = b.publisher(protocol.KEY_MAP_EVENT, protocol.SCHEMA_MAP)

        def on_status(params, payload):
            last = self.pub_status.last
            body = {k: v for k, v in last.items() if k not in ("schema", "robot_id", "seq", "stamp", "mono")} if last else self.status_body()
            body.update(state=self.state, uptime_s=time.monotonic() - self.t_start, counters=dict(self.counters),
                        last_error=self.last_error, map=self.map_summary)
            msg = protocol.stamp(body, schema=protocol.SCHEMA_STATUS, robot_id=self.cfg.robot_id,
                                 seq=max(self.pub_status.next_seq - 1, 0))  # as fresh as the last status sent
            return protocol.encode(msg), protocol.encoding_for(protocol.SCHEMA_STATUS)

        def on_map(params, payload):
            if self.map is None:
                raise QueryError("no map loaded")
            if protocol.wants_map_bytes(params):
                return self.map_bytes, protocol.OCTET_STREAM
            msg = protocol.stamp(dict(self.map_summary, **mapfile.summary(self.map)), schema=protocol.SCHEMA_MAPINFO,
                                 robot_id=self.cfg.robot_id, seq=0)
            return protocol.encode(msg), protocol.encoding_for(protocol.SCHEMA_MAPINFO)

        def on_map_load(params, payload):
            if not payload:
                raise QueryError("map/load needs the .lensmap bytes as the query payload")
            reply: queue.Queue = queue.Queue(maxsize=1)
            try:
                self.pending.put_nowait(MapCandidate("remote", data=bytes(payload), reply=reply))
            except queue.Full:
                raise QueryError("busy: map loads are already pending") from None
            try:
                event, map_id, reason, ms = reply.get(timeout=10.0)
            except queue.Empty:
                raise QueryError("the daemon did not take the map within 10 s") from None
            msg = protocol.stamp(protocol.map_event_body(event=event, origin="remote", map_id=map_id, reason=reason,
                                                         swap_ms=ms), schema=protocol.SCHEMA_MAP,
                                 robot_id=self.cfg.robot_id, seq=0)
            return protocol.encode(msg), protocol.encoding_for(protocol.SCHEMA_MAP)

        b.queryable(protocol.KEY_STATUS, on_status)
        b.queryable(protocol.KEY_MAP, on_map)
        if self.cfg.map.allow_remote_load:
            b.queryable(protocol.KEY_MAP_LOAD, on_map_load)
        self.token = b.liveliness_token()

    # -- the loop ----------------------------------------------------------------------

    def _close_bin(self, spikes: np.ndarray, t0: int, bin_us: int) -> None:
        m = self.map
        self._closed_mono = time.monotonic()  # the moment the bin is known complete
        n_in = self.device.stats().get("input_events", 0)
        bin_inputs = max(n_in - self._inputs_mark, 0)  # up to the watermark: ~ this bin
        self._inputs_mark = n_in
        counts = count_spikes(spikes, m.shape[2], t0, bin_us, 1)[0]
        total = int(counts.sum())
        estimate = total >= self.cfg.matcher.min_spikes
        if estimate:
            single = pipeline.scores(m, counts[None, :].astype(np.float64), "chip")[0]
        else:
            single = np.zeros(m.shape[2])  # votes for nobody, keeps the sequence aligned
        match = self.matcher.push(single)
        self.counters["bins"] += 1
        self.counters["estimates" if estimate else "no_estimates"] += 1
        if estimate:
            status, place = ("warming_up" if match.warming_up else "ok"), match.place
        else:
            status, place = "no_estimate", None
        p = m.places[place] if place is not None else None
        body = protocol.place_body(
            bin=self.bin_index, bin_start_us=t0, bin_end_us=t0 + bin_us, status=status,
            place=place, name=p.name if p else None, position=p.position if p else None,
            score=match.score if place is not None else None, margin=match.margin if place is not None else None,
            top_k=match.top_k if place is not None else (), warmup=match.warming_up, bins_seen=match.bins,
            sequence_length=self.matcher.length, spikes=total, map_id=self.map_id,
            closed_mono=self._closed_mono,
            input_events=int(bin_inputs),
            latency_ms=(time.monotonic() - self._closed_mono) * 1000.0,
        )
        self._safe_put(self.pub_place, body)
        self.bin_index += 1

    def _reload(self) -> None:
        sdnotify.reloading("reloading configuration and maps")
        self.state = "reloading"
        try:
            cfg = load_config(self.config_path, self.overrides)
            restart = [s for s in ("zenoh", "device", "log") if getattr(cfg, s) != getattr(self.cfg, s)]
            self.cfg = cfg  # matcher, map, power settings now; bus, device, log on restart
            log.info("configuration reloaded", path=self.config_path,
                     needs_restart=restart or None)
        except ConfigError as e:
            self.last_error = f"reload refused: {e}"
            log.error("configuration reload refused; keeping the old one", error=str(e))
        self.watcher = MapWatcher(Path(self.cfg.map.dir))
        swapped = any(self._install(MapCandidate("reload", path=p)) for p in self.watcher.prime()[:1])
        if not swapped and self.map is not None:  # same map: the matcher settings may have changed
            self.matcher = self._new_matcher(self.map)
        self.state = "running"
        self._status_dirty = True
        sdnotify.ready("running")

    def _recover_device(self, err: Exception) -> bool:
        """The device vanished: say so, keep the bus serving, reopen it when it is back.

        Status and queries keep answering (with ``last_error`` set); no place is invented
        meanwhile. Returns False if a stop was asked for before the device came back.
        """
        self.counters["errors"] += 1
        self.last_error = f"device lost: {err}"
        log.error("device lost; retrying", error=str(err))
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
                dev.load_map(self.map)
            except (DeviceError, OSError) as e:
                self.last_error = f"device lost: {err}; reopening: {e}"
                if time.monotonic() - self._t_status >= self.cfg.zenoh.status_period_s:
                    self._publish_status()
                continue
            self.device = dev
            self.matcher.reset()
            log.info("device back", device=dev.info())
            self.last_error = f"device was lost ({err}); reopened"
            self._publish_status()
            return True
        return False

    def run(self) -> int:
        cfg = self.cfg
        if cfg.track.enabled:
            log.warning("track.enabled is set, but this lensd has no pose track yet: no pose messages")
        self.device = self.device_factory(cfg)
        self._status_dirty = True
        self._open_bus()
        try:
            self._initial_map()
            bin_us = int(round(cfg.matcher.bin_s * 1e6))
            self.bin_index = 0
            bin_start = 0
            buf: list[np.ndarray] = []
            self.state = "running"
            self._publish_status()
            sdnotify.ready("localising")
            wd = sdnotify.watchdog_interval_s()
            t_wd = t_poll = t_power = time.monotonic()
            stopping_at: int | None = None
            while True:
                c0 = time.thread_time()  # this thread only: the device runs in it
                try:
                    spikes, wm = self.device.read(0.05)
                except DeviceError as e:
                    if not self._recover_device(e):
                        break  # asked to stop while the device was gone
                    bin_start, buf = 0, []  # a reopened device starts its clock again
                    continue
                self.cpu_device_s += time.thread_time() - c0
                if len(spikes):
                    buf.append(spikes)
                while wm >= bin_start + bin_us:  # close every bin the watermark has passed
                    allsp = np.concatenate(buf) if buf else spikes[:0]
                    end = bin_start + bin_us
                    try:
                        self._close_bin(allsp[allsp["t"] < end], bin_start, bin_us)
                    except Exception as e:  # noqa: BLE001 - one bad bin must not stop the daemon
                        self.counters["errors"] += 1
                        self.last_error = f"bin {self.bin_index}: {type(e).__name__}: {e}"
                        log.exception("bin failed", bin=self.bin_index)
                        self.bin_index += 1
                    rest = allsp[allsp["t"] >= end]
                    buf = [rest] if len(rest) else []
                    bin_start = end
                    if stopping_at is not None:
                        break
                    if not self.pending.empty():  # swap between two bins
                        self._install(self.pending.get_nowait())
                        buf = []  # spikes of the old network past the bin: not the new map's
                if stopping_at is not None and bin_start > stopping_at:
                    break
                if self.stop_requested.is_set() and stopping_at is None:
                    self.state = "stopping"
                    sdnotify.stopping("finishing the current bin")
                    stopping_at = bin_start
                    if self.device.finished:
                        break
                now = time.monotonic()
                if self.reload_requested.is_set():
                    self.reload_requested.clear()
                    self._reload()
                if now - t_poll >= cfg.map.poll_s:
                    t_poll = now
                    for p in self.watcher.changed():
                        try:
                            self.pending.put_nowait(MapCandidate(f"file:{p}", path=p))
                        except queue.Full:
                            pass
                if now - t_power >= cfg.power.period_s:
                    t_power = now
                    pw = self.device.power()
                    if pw is not None:
                        self._safe_put(self.pub_power, protocol.power_body(
                            tracks=pw.tracks, source=pw.source, period_s=cfg.power.period_s))
                if self._status_dirty or now - self._t_status >= cfg.zenoh.status_period_s:
                    self._publish_status()
                if wd and now - t_wd >= wd:
                    t_wd = now
                    sdnotify.watchdog()
                if self.device.finished and self.pending.empty():
                    if wm < bin_start + bin_us:
                        # a finished recording: close the last partial bin and stop
                        self.stop_requested.set()
                        stopping_at = bin_start - 1
            self.state = "stopping"
            self._publish_status()
            log.info("stopped", **self.counters)
            return 0
        finally:
            self.close()

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.close()
            except Exception:  # noqa: BLE001
                pass
            self.bus = None
        if self.device is not None:
            self.device.close()


# --- command line -----------------------------------------------------------------------

#: command-line option -> configuration key (None values: option not given)
_OVERRIDES = {
    "robot_id": "robot_id", "map": "map.file", "map_dir": "map.dir", "device": "device.backend",
    "listen": "zenoh.listen", "connect": "zenoh.connect", "speed": "device.sim.speed",
    "source": "device.sim.source", "source_path": "device.sim.path",
}
#: flags that set a configuration key to a fixed value when given
_FLAGS = {"no_scouting": ("zenoh.scouting", False), "allow_remote_load": ("map.allow_remote_load", True),
          "loop": ("device.sim.loop", True)}


def _overrides(a) -> dict:
    o: dict = {}
    for opt, key in _OVERRIDES.items():
        v = getattr(a, opt)
        if v is not None and v != []:
            o[key] = list(v) if isinstance(v, list) else v
    for opt, (key, value) in _FLAGS.items():
        if getattr(a, opt):
            o[key] = value
    return o


def cmd_run(a) -> int:
    from lensd.log import configure_logging

    overrides = _overrides(a)
    try:
        cfg = load_config(a.config, overrides)
    except ConfigError as e:
        print(f"lensd: bad configuration: {e}", file=sys.stderr)
        return EX_CONFIG
    configure_logging(cfg.log.level, cfg.log.format)
    d = Daemon(cfg, a.config, overrides)
    signal.signal(signal.SIGTERM, lambda *_: d.stop_requested.set())
    signal.signal(signal.SIGINT, lambda *_: d.stop_requested.set())
    signal.signal(signal.SIGHUP, lambda *_: d.reload_requested.set())
    try:
        return d.run()
    except NoMapError as e:
        log.error("no map", error=str(e))
        print(f"lensd: {e}", file=sys.stderr)
        return EX_DATAERR
    except DeviceError as e:
        log.error("device error", error=str(e))
        print(f"lensd: {e}", file=sys.stderr)
        return 69  # EX_UNAVAILABLE
    except Exception as e:  # noqa: BLE001
        from lensd.bus import BusError

        if isinstance(e, BusError):
            print(f"lensd: {e}", file=sys.stderr)
            return 69
        raise


def cmd_push(a) -> int:
    """``lensd map push MAP ROBOT_ID``: send a map to a daemon's map/load queryable."""
    from lensd import mapfile as mf
    from lensd.bus import Bus
    from lensd.config import ZenohConfig

    data = Path(a.file).read_bytes()
    mf.loads(data)  # refuse locally what the daemon would refuse
    zc = ZenohConfig(mode="client" if a.connect else "peer", listen=(), connect=tuple(a.connect or ()), scouting=not a.connect)
    with Bus.open(zc) as bus:
        replies = bus.get(protocol.key(zc.key_prefix, a.robot_id, protocol.KEY_MAP_LOAD), payload=data, timeout=a.timeout)
    if not replies:
        print(f"lensd: no reply from {a.robot_id} (is map.allow_remote_load on?)", file=sys.stderr)
        return 1
    for r in replies:
        try:
            msg = r.decode(protocol.SCHEMA_MAP)
        except Exception:  # noqa: BLE001
            print(f"lensd: {a.robot_id} refused: {r.error_reason() if hasattr(r, 'error_reason') else r}", file=sys.stderr)
            return 1
        print(f"{a.robot_id}: map {msg.get('map_id')} {msg.get('event')}" + (f": {msg.get('reason')}" if msg.get("reason") else ""))
        return 0 if msg.get("event") == "loaded" else 1
    return 1


def add_arguments(sub, map_sub) -> None:
    r = sub.add_parser("run", help="run the daemon (software Speck on the demo route by default)")
    r.add_argument("--config", help="TOML configuration (default: none; every key has a default)")
    r.add_argument("--robot-id")
    r.add_argument("--map", help="a .lensmap to load first")
    r.add_argument("--map-dir", help="directory of maps, watched for new ones")
    r.add_argument("--device", choices=("auto", "sim", "speck"))
    r.add_argument("--listen", action="append", metavar="ENDPOINT")
    r.add_argument("--connect", action="append", metavar="ENDPOINT")
    r.add_argument("--no-scouting", action="store_true", help="multicast scouting off")
    r.add_argument("--speed", type=float, help="sim: times real time")
    r.add_argument("--source", choices=("synthetic", "events", "frames"), help="sim: event source")
    r.add_argument("--source-path", help="sim: event file or frame directory")
    r.add_argument("--loop", action="store_true", help="sim: replay the event source forever")
    r.add_argument("--allow-remote-load", action="store_true", help="serve map/load")
    r.set_defaults(func=cmd_run)
    p = map_sub.add_parser("push", help="send a map to a running daemon (needs map.allow_remote_load)")
    p.add_argument("file", metavar="MAP")
    p.add_argument("robot_id")
    p.add_argument("--connect", action="append", metavar="ENDPOINT")
    p.add_argument("--timeout", type=float, default=10.0)
    p.set_defaults(func=cmd_push)
