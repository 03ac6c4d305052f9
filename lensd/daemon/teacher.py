"""The daemon's teach component: ``map/teach`` records a drive and builds its map meanwhile.

One small adapter around :mod:`lensd.teach.build` (the numerical core) and
:class:`lensd.io.recording.EventRecorder`, plugged into the daemon as an
:class:`~lensd.daemon.output.Output` (its per-bin hook runs on the loop thread, which owns the
device) plus one queryable:

- ``start``: from the next bin on, the device hands its sensor events to a recorder
  (``Device.set_event_tap``; on a Speck the raw sensor monitor, so the chip keeps
  localising) that appends them to an ``.npy`` in ``map.teach_dir`` — nothing is held in
  memory. ``extend=1`` makes the drive extend the serving map instead of a new one.
- ``stop``: the tap is removed at the next bin, and a background thread (lowered priority)
  builds the map (or the extension), validates it for use, fit-checks it, writes it into
  ``map.dir`` and has the map loader load it (``load=0``: written, not loaded). The loop
  keeps closing every bin meanwhile. An optional positions CSV travels as the payload, its
  times on the device clock or the wall clock (``positions_clock`` device|wall|auto): the
  recording's first bin anchors one to the other, and is kept in its sidecar
  ``FILE.npy.json`` as ``lensd record`` does (:mod:`lensd.io.recording`). Without a payload,
  the positions recorded from ROS 2 (``start positions_topic=/odom``, with the daemon's
  ``[ros]`` settings, :mod:`lensd.ros.positions`) beside the recording are used.
- ``status``: where the teach is. ``cancel``: drop the recording, build nothing.

Progress and the outcome are ``lensd.map/1`` events on ``map/event`` (``teach_started``,
``teach_progress``, ``teach_built``, ``teach_failed``, with a ``teach`` field); the new map's
own ``loaded``/``rejected`` follows as for any map. A teach that fails says why and leaves
the serving map alone.
"""
from __future__ import annotations

import math
import os
import queue
import re
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from lensd.bus import protocol
from lensd.core.matching import DEFAULT_SEQUENCE_LENGTH
from lensd.daemon.output import Output
from lensd.errors import LensdError, describe

log = structlog.get_logger("lensd.teach")

#: how long a start/stop/cancel query waits for the loop to take it (it does at each bin)
REQUEST_TIMEOUT_S = 5.0
"""How long a request waits for the loop when the asker gives no ``timeout`` parameter."""
MAX_REQUEST_TIMEOUT_S = 600.0


def pending_path(recording: Path, suffix: str) -> Path:
    """``teach-X.npy`` -> ``teach-X.npy<suffix>``: the files of a build beside its recording."""
    return recording.with_name(recording.name + suffix)


class _Ticket:
    """One request between a query thread and the loop: taken by the loop or abandoned by
    the asker, never both, so a request is either done (and reported) or refused (and not
    done). Whoever moves it out of "pending" first wins."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.state = "pending"

    def _move(self, to: str) -> bool:
        with self._lock:
            if self.state != "pending":
                return False
            self.state = to
            return True

    def take(self) -> bool:
        return self._move("taken")

    def abandon(self) -> bool:
        return self._move("abandoned")


def _budget(params: dict[str, str], started: float) -> float:
    """Seconds left for a request: the asker's ``timeout`` (its query's), less what was
    spent already and a margin for the reply to travel, so the answer arrives in time."""
    try:
        asked = float(params.get("timeout", REQUEST_TIMEOUT_S))
    except ValueError:
        asked = REQUEST_TIMEOUT_S
    if not math.isfinite(asked) or asked <= 0:
        asked = REQUEST_TIMEOUT_S
    asked = min(asked, MAX_REQUEST_TIMEOUT_S)
    return asked * 0.9 - 0.5 - (time.monotonic() - started)
#: how long the builder waits for the map loader to try the new map
INSTALL_TIMEOUT_S = 30.0
#: at most one progress event per this many seconds
PROGRESS_PERIOD_S = 1.0
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def _flag(params: dict[str, str], key: str, default: bool) -> bool:
    v = params.get(key)
    if v is None:
        return default
    if v.lower() in ("1", "true", "yes", "on", ""):
        return True
    if v.lower() in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{key} must be 1 or 0, got {v!r}")


#: the most places a teach's ``segment_places`` may ask for (a Speck2f holds a few thousand)
MAX_SEGMENT_PLACES = 100_000


def _segment_places(params: dict[str, str]) -> int | None:
    """``segment_places``: a new map as an atlas of segments of at most that many places."""
    v = params.get("segment_places")
    if v is None:
        return None
    try:
        n = int(v)
    except ValueError:
        raise ValueError(f"segment_places must be an integer, got {v!r}") from None
    if not 2 <= n <= MAX_SEGMENT_PLACES:
        raise ValueError(f"segment_places must be 2..{MAX_SEGMENT_PLACES}, got {v!r}")
    return n


def _positive(params: dict[str, str], key: str) -> float | None:
    v = params.get(key)
    if v is None:
        return None
    try:
        x = float(v)
    except ValueError:
        raise ValueError(f"{key} must be a number, got {v!r}") from None
    if not (x > 0 and np.isfinite(x)):
        raise ValueError(f"{key} must be > 0, got {v!r}")
    return x


class Teacher(Output):
    """An :class:`~lensd.daemon.output.Output` of the daemon (see the module docstring):
    ``on_bus`` declares ``map/teach``, ``on_estimate`` runs the requests. Thread use: ``on_query`` on zenoh's threads (hands
    requests to the loop and waits), ``on_estimate`` on the loop thread (owns the device
    and the recorder), the builder on its own thread (publishes progress, talks to the
    map loader through its queue)."""

    name = "teach"

    def __init__(self, daemon) -> None:
        self.d = daemon
        self._requests: queue.Queue = queue.Queue(maxsize=4)
        self.state = "idle"
        self.extend = False
        self.events = 0
        self.seconds = 0.0
        self.detail: dict[str, Any] = {}  # places, map_id, file, loaded, reason, stage...
        self._recorder = None
        self._device = None
        self._t_start_us: int | None = None
        self._clock = None  # rospositions.LiveClock of the recording: its first pair anchors the sidecar
        self._params: dict[str, str] = {}
        self._tap_error: str | None = None
        self._builder: threading.Thread | None = None
        self._t_progress = 0.0
        self._positions = None  # a rospositions.PositionsRecorder while recording with positions_topic
        self._pos_summary: dict[str, Any] | None = None
        self._tried: set[Path] = set()  # interrupted builds looked at (resumed once per run)
        self._closing = False
        self._monitor = None  # recording.RecordingMonitor: progress and the free-space floor

    # -- what it says ------------------------------------------------------------------

    def _set(self, **kw: Any) -> None:
        """Update the details by one assignment (other threads read them): None removes."""
        d = {**self.detail, **kw}
        self.detail = {k: v for k, v in d.items() if v is not None}

    def body(self) -> dict[str, Any]:
        return protocol.teach_body(state=self.state, extend=self.extend, seconds=self.seconds, events=self.events,
                                   **self.detail)

    def _event(self, event: str, reason: str | None = None, map_id: str | None = None) -> None:
        self.d._publish_map_event(event, "teach", map_id, reason, None, teach=self.body())

    # -- zenoh side ------------------------------------------------------------------------

    def on_query(self, params: dict[str, str], payload: bytes | None):
        from lensd.bus.session import QueryError

        action = params.get("action", "status")
        if action == "status":
            return self.d.bus.encode(protocol.SCHEMA_TEACH, self.body())
        if action not in ("start", "stop", "cancel"):
            raise QueryError(f"unknown teach action {action!r} (start, stop, status, cancel)", error="bad_request")
        started = time.monotonic()
        params = dict(params)
        body: Any = bytes(payload) if payload else None
        if action == "stop" and body is not None:
            # a positions CSV of tens of MB takes seconds to parse: here, on the query's thread,
            # within the asker's time and without stalling the loop (places keep coming)
            try:
                body = self._parse_positions(params, body)
            except ValueError as e:
                raise QueryError(describe(e), error="bad_request") from None
        budget = _budget(params, started)
        if budget <= 0:  # the asker will have stopped listening: do nothing rather than unseen
            raise QueryError(f"refused: no time left of the asker's timeout for the {action} request (nothing was done)",
                             error="busy")
        reply: queue.Queue = queue.Queue(maxsize=1)
        ticket = _Ticket()
        try:
            self._requests.put_nowait((action, params, body, reply, ticket))
        except queue.Full:
            raise QueryError("busy: teach requests are already pending", error="busy") from None
        try:
            res = reply.get(timeout=budget)
        except queue.Empty:
            if ticket.abandon():  # the loop never took it: nothing was done
                raise QueryError(f"refused: the daemon did not take the {action} request within {budget:.1f} s "
                                 "(nothing was done; ask again, with a longer --timeout)", error="busy") from None
            try:  # taken: it is being done; its outcome is what the asker must hear
                res = reply.get(timeout=30.0)
            except queue.Empty:
                raise QueryError(f"the {action} request was taken but did not finish in time") from None
        if isinstance(res, str):
            raise QueryError(res)
        return self.d.bus.encode(protocol.SCHEMA_TEACH, res)

    def _parse_positions(self, params: dict[str, str], payload: bytes):
        """The positions CSV of a stop as a track (ValueError with the reason)."""
        from lensd.teach import route

        clock = params.get("positions_clock", "auto")
        if clock not in route.CLOCKS:
            raise ValueError(f"positions_clock must be one of {', '.join(route.CLOCKS)}, got {clock!r}")
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError("the positions payload must be UTF-8 CSV text") from None
        return route.parse_positions(text, origin=self._origin(), where="positions payload")

    # -- loop side -------------------------------------------------------------------------

    def on_bus(self, bus) -> None:
        """Declare ``map/teach`` (a positions CSV may come as the payload of a stop)."""
        bus.queryable(protocol.KEY_MAP_TEACH, self.on_query, max_payload=self.d.cfg.map.max_bytes)

    def status(self) -> dict[str, Any] | None:
        """The status message's ``teach`` field while a teach is under way (not idle)."""
        return None if self.state == "idle" else self.body()

    def on_estimate(self, est, loaded) -> None:
        """Each closed bin: take pending requests, keep the recording's figures; when no
        teach is running, resume a build an earlier stop of the daemon interrupted."""
        if self.state not in ("recording", "building") and not self._requests.qsize():
            self._resume_pending()
        if self.state == "recording":
            from lensd.ros.positions import observe_device

            observe_device(self._clock, self.d.device, mark=est.bin_end_us)  # the wall/device pair, every bin
            if self._t_start_us is None:
                self._t_start_us = est.bin_start_us
                self._write_sidecar()  # anchored at once: a recording a crash leaves is anchored too
            self.seconds = max(0.0, (est.bin_end_us - self._t_start_us) / 1e6)
            if self._positions is not None:
                self._set(positions=self._positions.counters["written"])
            snap = self._monitor.check() if self._monitor is not None else None
            if snap is not None:
                self._set(**snap.fields())
            if self._tap_error is not None:
                self._abort(f"recording failed: {self._tap_error}")
            elif snap is not None and snap.stop:
                log.warning("teach recording ended: free-space floor", reason=snap.stop, bytes=snap.bytes)
                self._stop_and_build({}, None)
                self._set(stopped=snap.stop, **snap.fields())
                self._event("teach_progress", snap.stop)
            elif self.d.device is not self._device:
                self._abort("the device was lost and reopened during the recording; teach again")
            elif self.seconds >= self.d.cfg.map.teach_max_s:
                log.warning("teach recording reached map.teach_max_s; building", seconds=self.seconds)
                self._stop_and_build({}, None)
        while True:
            try:
                action, params, payload, reply, ticket = self._requests.get_nowait()
            except queue.Empty:
                break
            if not ticket.take():  # the asker gave up before the loop got to it: do nothing
                log.info("teach request dropped: its asker had given up", action=action)
                continue
            try:
                res = getattr(self, f"_do_{action}")(params, payload)
            except (ValueError, LensdError) as e:
                res = describe(e)
            except Exception as e:
                log.exception("teach request failed", action=action)
                res = f"internal error: {type(e).__name__}: {describe(e, 200)}"
            try:
                reply.put_nowait(res)
            except queue.Full:
                pass

    def _write_sidecar(self, *, finished: bool = False) -> None:
        from lensd.io.recording import write_sidecar

        a = self._clock.anchor(observed=finished)
        try:
            write_sidecar(self._recorder.path, events=self._recorder.count, wall_time_s=None if a is None else a.wall_s,
                          device_t_us=None if a is None else a.device_us, rate=1.0 if a is None else a.rate,
                          device=self._device.info())
        except OSError as e:
            log.warning("cannot write the recording's sidecar", file=str(self._recorder.path), error=describe(e, 200))

    def _tap(self, ev: np.ndarray) -> None:
        """The device's event tap (loop thread): append, never raise into the device."""
        if self._recorder is None or self._tap_error is not None:
            return
        try:
            self._recorder.append(ev)
            self.events = self._recorder.count
        except Exception as e:
            self._tap_error = describe(e, 200)

    def _do_start(self, params: dict[str, str], payload) -> dict:
        if self.state in ("recording", "building"):
            raise ValueError(f"a teach is already {self.state}; stop (or cancel) it first")
        extend = _flag(params, "extend", False)
        if extend and self.d.loaded is None:
            raise ValueError("extend needs a serving map")
        if extend and self.d.loaded.atlas is not None:
            raise ValueError("extend extends a map, and an atlas is serving: teach a new route (without extend)")
        if _segment_places(params) is not None and extend:
            raise ValueError("segment_places makes a new route an atlas; it does not go with extend")
        every_s, every_m = _positive(params, "place_every"), _positive(params, "place_every_m")
        _flag(params, "load", True)
        _segment_places(params)
        if every_s is not None and every_m is not None:
            raise ValueError("give place_every (seconds) or place_every_m (metres), not both")
        from lensd.teach.route import spacing_problem

        problem = spacing_problem(every_s, every_m)  # at start: not after a drive was recorded
        if problem:
            raise ValueError(f"place_every{'_m' if every_m is not None else ''}: {problem}")
        name = params.get("name")
        if name is not None and (not _NAME_RE.match(name) or name.startswith(".")):
            raise ValueError("name: 1-64 characters from A-Z a-z 0-9 _ . - (not starting with '.')")
        from lensd.io.recording import EventRecorder

        tdir = Path(self.d.cfg.map.teach_dir)
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        try:
            tdir.mkdir(parents=True, exist_ok=True)
            rec = EventRecorder(tdir / f"teach-{stamp}.npy")
        except (OSError, LensdError) as e:
            raise ValueError(f"cannot record into map.teach_dir {tdir}: {describe(e, 200)}") from None
        try:
            self.d.set_event_tap("teach", self._tap)
        except LensdError as e:
            rec.close()
            os.unlink(rec.path)
            raise ValueError(f"cannot record from this device: {describe(e, 200)}") from None
        from lensd.ros.positions import LiveClock

        clock = LiveClock(self.d.device.clock_rate)
        try:
            self._positions = self._open_positions(params, rec.path, clock)
        except (ValueError, LensdError) as e:
            self.d.set_event_tap("teach", None)
            rec.close()
            os.unlink(rec.path)
            raise ValueError(f"positions_topic: {describe(e, 300)}") from None
        self._pos_summary = None
        from lensd.io.recording import RecordingMonitor

        rc = self.d.cfg.recording
        self._monitor = RecordingMonitor(rec, int(rc.min_free_mb * 1e6), every_s=rc.progress_period_s)
        self._recorder, self._device = rec, self.d.device
        self._params, self._tap_error, self._t_start_us, self._clock = params, None, None, clock
        self.state, self.extend, self.events, self.seconds = "recording", extend, 0, 0.0
        self.detail = {"file": str(rec.path)}
        if self._positions is not None:
            self.detail["positions"] = 0
        log.info("teach started", extend=extend, recording=str(rec.path))
        self._event("teach_started")
        return self.body()

    def _open_positions(self, params: dict[str, str], path: Path, clock):
        """The recorder for ``positions_topic`` (and ``positions_type``, ``positions_stamp``)
        on the daemon's bus with its ``[ros]`` settings, its stamps put on the device clock
        by ``clock`` (observed now); None without a topic."""
        topic = params.get("positions_topic")
        if not topic:
            return None
        from lensd.ros import formats as ros
        from lensd.ros import positions as rospositions

        kind = params.get("positions_type", "auto")
        if kind != "auto" and kind not in rospositions.KINDS:
            raise ValueError(f"positions_type must be auto or one of {', '.join(rospositions.KINDS)}, got {kind!r}")
        rcfg = self.d.cfg.ros
        rospositions.observe_device(clock, self.d.device)
        codec = ros.Codec(ros.load_typestore(rcfg.distro), rcfg.distro)
        pos = rospositions.PositionsRecorder(self.d.bus, rcfg, topic, rospositions.beside_path(path), clock,
                                             kind=None if kind == "auto" else kind,
                                             stamp=params.get("positions_stamp", "header"), codec=codec)
        log.info("teach records positions", topic=pos.topic, key=pos.key, file=str(pos.csv.path))
        return pos

    def _untap(self) -> None:
        try:
            if self._device is not None and self._device is self.d.device:
                self.d.set_event_tap("teach", None)
            elif self._device is not None:
                self._device.set_event_tap(None)
        except LensdError:
            pass
        if self._recorder is not None and not self._recorder.closed:
            self._recorder.close()
            self._write_sidecar(finished=True)  # at the rate the recording's clock kept
        if self._positions is not None:
            pos, self._positions = self._positions, None
            try:
                self._pos_summary = pos.close()
                self._set(positions=self._pos_summary["rows"])
            except Exception as e:  # noqa: BLE001 - the events are what matters; say why
                log.warning("teach positions did not close cleanly", error=describe(e, 200))

    def _abort(self, reason: str) -> None:
        self._untap()
        self._set(reason=reason)
        self.state = "failed"
        log.error("teach failed", reason=reason)
        self._event("teach_failed", reason)

    def _do_cancel(self, params, payload) -> dict:
        if self.state != "recording":
            raise ValueError(f"no teach is recording (state {self.state})")
        self._untap()
        from lensd.io.recording import sidecar_path
        from lensd.ros.positions import beside_path

        for f in (self._recorder.path, beside_path(self._recorder.path), sidecar_path(self._recorder.path)):
            try:
                os.unlink(f)
            except OSError:
                pass
        self.state = "idle"
        self.detail = {"reason": "cancelled"}
        log.info("teach cancelled; the recording is deleted", seconds=self.seconds, events=self.events,
                 recording=str(self._recorder.path))
        self._event("teach_failed", "cancelled")
        return self.body()

    def _do_stop(self, params, payload) -> dict:
        if self.state != "recording":
            raise ValueError(f"no teach is recording (state {self.state})")
        return self._stop_and_build(params, payload)

    def _stop_and_build(self, params, payload) -> dict:
        track = None
        if payload is not None:  # checked before the recording stops: a bad payload can be sent again
            from lensd.teach import build as teach
            from lensd.teach import route

            # parsed on the query's thread (on_query); bytes only from a caller in this process
            track = self._parse_positions(params, payload) if isinstance(payload, (bytes, bytearray)) else payload
            clock = params.get("positions_clock", "auto")
            rec, anchor = self._recorder, self._clock.anchor(observed=True)
            if route.track_clock(track, clock) == "wall" and anchor is None:
                raise ValueError("wall-clock positions need the recording's clock anchor, and no bin has closed "
                                 "since the teach started; stop again after a bin")
            if rec.count:
                track = teach.device_track(track, rec.path, clock, anchor=anchor, where="positions payload",
                                           span=(rec.t_first, rec.t_last))
        self._untap()
        if track is None and self._pos_summary is not None:
            track = self._recorded_track()
        self.state = "building"
        self.detail = {"file": str(self._recorder.path), "stage": "recorded", "bytes": self._recorder.bytes,
                       "positions": None if self._pos_summary is None else self._pos_summary["rows"]}
        serving = self.d.loaded
        merged = dict(self._params, **params)
        self._save_pending(self._recorder.path, track, merged, serving)
        self._start_builder(self._recorder.path, track, merged, serving)
        log.info("teach stopped; building", seconds=self.seconds, events=self.events, extend=self.extend)
        return self.body()

    # -- a build interrupted by a stop of the daemon is resumed at its next start ----------------

    def _start_builder(self, path: Path, track, params: dict[str, str], serving) -> None:
        # never resumed by this run: its pending marker lives until the build's end, and the
        # loop looks for markers as soon as the state leaves "building" (a slow host showed it
        # rebuilding a recording it had just built)
        self._tried.add(path)
        args = (path, track, params, serving, self.d.cfg)
        self._builder = threading.Thread(target=self._build, args=args, name="lensd-teach-build", daemon=True)
        self._builder.start()

    def _save_pending(self, path: Path, track, params: dict[str, str], serving) -> None:
        """What a build needs besides the recording, beside it (``<recording>.build.json``,
        and the stop's positions as ``.build-track.npz``): removed when the build has an
        outcome, left for the next start when the daemon stops first."""
        import json

        from lensd.io.fileio import atomic_write

        track_file = None
        try:
            if track is not None:
                track_file = pending_path(path, ".build-track.npz")
                with open(track_file, "wb") as f:
                    np.savez(f, t=np.asarray(track.t), xy=np.asarray(track.xy),
                             origin=np.asarray(track.origin if track.origin is not None else [], dtype=np.float64))
            doc = {"version": 1, "recording": path.name, "params": params, "extend": bool(self.extend),
                   "extends_map": serving.map.map_id if (self.extend and serving is not None) else None,
                   "events": int(self.events), "seconds": float(self.seconds),
                   "track": None if track_file is None else track_file.name}
            atomic_write(pending_path(path, ".build.json"), json.dumps(doc).encode())
        except OSError as e:  # the build still runs; only its resumption is lost
            log.warning("cannot keep the teach build's parameters beside the recording; it cannot be resumed "
                        "if the daemon stops during it", file=str(path), error=describe(e, 200))

    @staticmethod
    def _clear_pending(path: Path) -> None:
        for suffix in (".build.json", ".build-track.npz"):
            try:
                os.unlink(pending_path(path, suffix))
            except OSError:
                pass

    def _resume_pending(self) -> None:
        """At the first bins after a start (loop thread): resume the oldest build a stop of
        the daemon interrupted (``map.teach_dir/*.npy.build.json``), one at a time."""
        import json

        from lensd.teach import route

        tdir = Path(self.d.cfg.map.teach_dir)
        try:
            pending = sorted(tdir.glob("*.npy.build.json"), key=lambda p: p.stat().st_mtime)
        except OSError:
            return
        for doc_path in pending:
            rec = doc_path.with_name(doc_path.name[: -len(".build.json")])
            if rec in self._tried:
                continue
            self._tried.add(rec)
            try:
                doc = json.loads(doc_path.read_text(encoding="utf-8"))
                params = {str(k): str(v) for k, v in dict(doc.get("params") or {}).items()}
                track = None
                if doc.get("track"):
                    with np.load(tdir / Path(str(doc["track"])).name, allow_pickle=False) as z:
                        o = z["origin"]
                        track = route.Track(z["t"], z["xy"], tuple(map(float, o)) if len(o) == 2 else None)
                if not rec.is_file():
                    raise ValueError(f"its recording {rec} is gone")
            except (OSError, ValueError, KeyError, TypeError, LensdError) as e:
                log.error("teach build not resumed: its parameters cannot be read", file=str(doc_path),
                          error=describe(e, 200))
                self._event("teach_failed", f"build of {rec} not resumed: {describe(e, 200)} (the recording is kept)")
                self._clear_pending(rec)
                continue
            serving = self.d.loaded
            self.extend = bool(doc.get("extend"))
            if self.extend and (serving is None or serving.map.map_id != doc.get("extends_map")):
                reason = (f"the build of {rec} extended map {doc.get('extends_map')}, which is not serving now; "
                          "the recording is kept (lensd map extend can build it)")
                log.error("teach build not resumed", reason=reason)
                self._event("teach_failed", reason)
                self._clear_pending(rec)
                continue
            self.events, self.seconds = int(doc.get("events") or 0), float(doc.get("seconds") or 0.0)
            self._params = params
            self.state = "building"
            self.detail = {"file": str(rec), "stage": "resumed"}
            log.warning("teach build resumed: the daemon stopped during it", recording=str(rec), extend=self.extend)
            self._event("teach_progress", f"build resumed after an interrupted one (recording {rec})")
            self._start_builder(rec, track, params, serving)
            return

    def _origin(self):
        """The local frame GPS positions are projected into: the serving map's when extending."""
        from lensd.teach import build as teach

        return teach.map_origin(self.d.loaded.map) if (self.extend and self.d.loaded) else None

    def _recorded_track(self):
        """The positions recorded from ROS 2 beside the recording, as a track; None (and a
        log line) when there are too few or they do not make one (the map is then built
        without positions, or refused if distance places were asked for)."""
        from lensd.ros.positions import beside_path
        from lensd.teach import route

        path = beside_path(self._recorder.path)
        try:
            return route.parse_positions(path.read_text(encoding="utf-8"), origin=self._origin(), where=str(path))
        except (OSError, LensdError) as e:
            log.warning("teach positions not used", file=str(path), reason=describe(e, 200),
                        topic=self._pos_summary.get("topic") if self._pos_summary else None)
            return None

    # -- builder thread --------------------------------------------------------------------

    def _progress(self, done: int, total: int, what: str = "") -> None:
        self._set(stage=what or "training", done=int(done), total=int(total))
        now = time.monotonic()
        if now - self._t_progress >= PROGRESS_PERIOD_S or done >= total:
            self._t_progress = now
            self._event("teach_progress")

    def _build(self, path: Path, track, params: dict[str, str], serving, cfg) -> None:
        from lensd.daemon.localiser import prepare_map, prepare_segment, sequence_length
        from lensd.io import atlas as atlasfile
        from lensd.io import mapfile
        from lensd.io.fileio import atomic_write
        from lensd.io.mapfile import Preprocessing
        from lensd.teach import build as teach

        try:  # build at a lower priority than the loop (Linux: per thread)
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        except (AttributeError, OSError):
            pass
        t0 = time.monotonic()
        try:
            every_s, every_m = _positive(params, "place_every"), _positive(params, "place_every_m")
            if self.events == 0:
                raise ValueError("the recording holds no events (was the device seeing anything?)")
            note = f"teach on {cfg.robot_id}"
            if self.extend:
                # an atlas when the extended map does not fit one chip
                got, rep = teach.extend(serving.map, path, track=track, every_s=every_s, every_m=every_m,
                                        progress=self._progress, atlas_when_full=True)
            else:
                pre = serving.map.preprocessing if serving is not None else Preprocessing()
                length = sequence_length(serving.map, cfg.matcher) if serving is not None else DEFAULT_SEQUENCE_LENGTH
                kind = serving.map.kind if serving is not None else "stdp"  # a map like the serving one
                # an atlas when the drive does not fit one chip (or with segment_places)
                got, rep = teach.build_route(path, pre=pre, track=track, every_s=every_s, every_m=every_m,
                                             sequence_length=length, source_note=note, model=kind,
                                             progress=self._progress, segment_places=_segment_places(params))
            if isinstance(got, atlasfile.Atlas):
                data = atlasfile.dumps(got)
                self._set(places=int(got.places), segments=len(got.segments), atlas_id=got.atlas_id,
                          stage="validating", done=None, total=None)
                back = atlasfile.loads(data, max_bytes=cfg.map.max_bytes)  # what the loader will check
                for k in range(len(back.segments)):  # every segment: each goes on the chip at its seam
                    prepare_segment(back, k, "teach", cfg.matcher, max_bytes=cfg.map.max_bytes)
                map_id, suffix = back.segments[0].map_id, atlasfile.SUFFIX
            else:
                m = got
                self._set(places=int(m.shape[2]), stage="validating", done=None, total=None)
                data = mapfile.dumps(m)
                prepare_map(data, "teach", cfg.matcher, max_bytes=cfg.map.max_bytes)  # what the loader will check
                map_id, suffix = m.map_id, ".lensmap"
            name = params.get("name") or f"{path.stem}{'-extended' if self.extend else ''}"
            final = Path(cfg.map.dir) / f"{name}{suffix}"
            tmp = final.with_name(f".{final.name}.teach")
            try:
                Path(cfg.map.dir).mkdir(parents=True, exist_ok=True)
                atomic_write(tmp, data)
            except OSError as e:
                raise ValueError(f"cannot write into map.dir {cfg.map.dir}: {describe(e, 200)}") from None
            load = _flag(params, "load", True)
            self._set(map_id=map_id, file=str(final), build_s=round(time.monotonic() - t0, 3),
                      stage="loading" if load else "written")
            reply: queue.Queue = queue.Queue(maxsize=1)
            self.d.loader.offer_install(tmp, final, load, reply)
            if load:
                try:
                    outcome = reply.get(timeout=INSTALL_TIMEOUT_S)
                except queue.Empty:
                    raise ValueError(f"the daemon did not load the new map within {INSTALL_TIMEOUT_S:g} s") from None
                if outcome.get("event") != "loaded":
                    raise ValueError(f"the new map was refused: {outcome.get('reason')}")
            else:
                outcome = reply.get(timeout=INSTALL_TIMEOUT_S)
                if outcome.get("event") != "written":
                    raise ValueError(f"the new map could not be written: {outcome.get('reason')}")
            self._set(loaded=load, stage="done")
            self.state = "done"
            log.info("teach built", map_id=map_id, file=str(final), loaded=load, **rep)
            self._event("teach_built", map_id=map_id)
        except (ValueError, LensdError) as e:
            self._fail_build(describe(e))
        except Exception as e:
            log.exception("teach build failed unexpectedly")
            self._fail_build(f"internal error: {type(e).__name__}: {describe(e, 200)}")
        if not self._closing:  # an outcome, reported: nothing to resume (unless the stop cut it short)
            self._clear_pending(path)

    def _fail_build(self, reason: str) -> None:
        self._set(reason=reason, done=None, total=None)
        self.state = "failed"
        log.error("teach failed", reason=reason)
        self._event("teach_failed", reason)

    def join(self, timeout: float | None = None) -> None:
        if self._builder is not None:
            self._builder.join(timeout)

    def close(self) -> None:
        self._closing = True
        if self.state == "recording":
            self._untap()
        elif self.state == "building" and self._builder is not None and self._builder.is_alive():
            path = self.detail.get("file")
            reason = f"build interrupted by the daemon's stop, recording kept at {path}; it is resumed at the next start"
            log.warning("teach build interrupted", recording=path, resumes="at the next start")
            self._set(reason=reason)
            try:
                self._event("teach_failed", reason)
            except Exception:  # noqa: BLE001 - the bus may be going: the log line is said
                pass
