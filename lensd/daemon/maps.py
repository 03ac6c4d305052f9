"""Where the daemon's maps come from: the watched directory, ``map/load`` and taught maps.

The loader reads and validates every candidate on its own thread and hands the loop a map
ready to swap in, or the reason it was refused; the loop never waits on a file.
"""
from __future__ import annotations

import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import structlog

from lensd.config import Config
from lensd.daemon.localiser import LoadedMap, prepare_map
from lensd.errors import LensdError, describe
from lensd.io import mapfile

log = structlog.get_logger("lensd.daemon")

#: remote map loads that may wait at once; more are refused as busy
MAX_PENDING_REMOTE = 4


@dataclass
class MapCandidate:
    origin: str  # what the map event's origin says: a file path, "remote", "demo"
    data: bytes | None = None
    path: Path | None = None
    reply: "queue.Queue | None" = None  # where map/load waits for the outcome


@dataclass
class Outcome:
    """What the loader made of a candidate: a map ready to swap in, or why not."""

    candidate: MapCandidate
    loaded: LoadedMap | None = None
    reason: str | None = None


class MapWatcher:
    """Polls the map directory for new or changed ``*.lensmap`` entries (no inotify needed).

    An entry is offered once per (size, mtime); files are written by rename, so a file seen
    under its final name is complete. Hidden files (``.name.tmp``) are ignored. Entries
    that are not regular files are offered too, so that they are rejected with a reason.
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
                try:
                    st = p.lstat()  # a dangling symlink: offer it, to say so
                except OSError:
                    continue
            out[p] = (st.st_size, st.st_mtime_ns)
        return out

    def changed(self) -> list[Path]:
        found = self._scan()
        new = [p for p, sig in found.items() if self._seen.get(p) != sig]
        self._seen = found
        return sorted(new, key=lambda p: found[p][1])


class MapLoader:
    """Reads and validates map candidates on its own thread; the loop only swaps.

    Candidates come from the watched directory (every new file, none dropped: the
    loader waits for the loop rather than discarding), from ``map/load`` (at most
    :data:`MAX_PENDING_REMOTE` waiting) and from SIGHUP (the directory re-read).
    """

    def __init__(self, config: Callable[[], Config], watcher: MapWatcher):
        self._config = config  # the daemon's current configuration (SIGHUP replaces it)
        self.watcher = watcher
        self.inbox: queue.Queue[MapCandidate | tuple[str, Path]] = queue.Queue()
        self.ready: queue.Queue[Outcome] = queue.Queue(maxsize=2)
        self._remote = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lensd-map-loader", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def offer_remote(self, data: bytes, reply: queue.Queue) -> bool:
        """Queue a remote map; False if too many are waiting already."""
        with self._lock:
            if self._remote >= MAX_PENDING_REMOTE:
                return False
            self._remote += 1
        self.inbox.put(MapCandidate("remote", data=data, reply=reply))
        return True

    def offer_install(self, tmp: Path, final: Path, load: bool, reply: queue.Queue) -> None:
        """A taught map written at ``tmp``: rename it to ``final`` and (``load``) load it, on
        the loader thread, so that the watcher does not offer the same file a second time.
        ``reply`` gets the map event body, or ``{"event": "written"}`` without ``load``."""
        self.inbox.put(("install", tmp, final, load, reply))

    def _install(self, tmp: Path, final: Path, load: bool, reply: queue.Queue) -> None:
        try:
            os.replace(tmp, final)
            st = final.stat()
        except OSError as e:
            reply.put({"event": "rejected", "reason": f"cannot install {final}: {e.strerror or e}"})
            return
        self.watcher._seen[final] = (st.st_size, st.st_mtime_ns)
        if load:
            self._handle(MapCandidate(str(final), path=final, reply=reply))
        else:
            reply.put({"event": "written", "reason": None})

    def rescan(self, directory: Path) -> None:
        """SIGHUP: watch ``directory`` (perhaps new) and offer its newest map again."""
        self.inbox.put(("rescan", directory))

    def prepare(self, cand: MapCandidate) -> Outcome:
        """Read and validate one candidate (also used at start, before the thread runs)."""
        cfg = self._config()
        try:
            data = cand.data if cand.data is not None else mapfile.read_bytes(cand.path, cfg.map.max_bytes)
            loaded = prepare_map(data, cand.origin, cfg.matcher, max_bytes=cfg.map.max_bytes)
        except LensdError as e:
            return Outcome(cand, reason=describe(e))
        except Exception as e:  # noqa: BLE001 - a bug in validation must not kill the loader
            log.exception("map validation failed unexpectedly", origin=cand.origin)
            return Outcome(cand, reason=f"internal error while validating: {type(e).__name__}: {describe(e, 200)}")
        return Outcome(cand, loaded=loaded)

    def _run(self) -> None:
        t_poll = 0.0
        while not self._stop.is_set():
            poll_s = self._config().map.poll_s
            try:
                item = self.inbox.get(timeout=max(0.01, min(0.2, t_poll + poll_s - time.monotonic())))
            except queue.Empty:
                item = None
            if isinstance(item, tuple) and item[0] == "install":  # a taught map (teacher.py)
                self._install(*item[1:])
            elif isinstance(item, tuple):  # ("rescan", directory)
                self.watcher = MapWatcher(item[1])
                for p in self.watcher.prime()[:1]:
                    self._handle(MapCandidate(str(p), path=p))
            elif item is not None:
                if item.origin == "remote":
                    with self._lock:
                        self._remote -= 1
                self._handle(item)
            if time.monotonic() - t_poll >= poll_s:
                t_poll = time.monotonic()
                for p in self.watcher.changed():
                    if self._stop.is_set():
                        return
                    self._handle(MapCandidate(str(p), path=p))

    def _handle(self, cand: MapCandidate) -> None:
        out = self.prepare(cand)
        while not self._stop.is_set():  # wait for the loop: nothing is dropped
            try:
                self.ready.put(out, timeout=0.2)
                return
            except queue.Full:
                continue
