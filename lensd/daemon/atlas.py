"""The daemon's host side of an atlas: the last bins of sensor events, the software Speck
on them for a segment that is not on the chip, and relocalisation from anywhere.

- :class:`EventHistory` keeps the last few bins of the device's sensor events (its event
  tap, :meth:`lensd.devices.Device.set_event_tap`), bounded in bins and in events.
- :func:`host_scores` runs a segment map's front end and software Speck over kept bins:
  the single-bin scores and place-layer totals the segment would have given on the chip.
  A seam's swap uses it to *warm* the incoming segment's matcher with the last L bins, so
  the new segment answers from its first bin on the chip; :class:`Warmer` does that on a
  thread of its own, so that the loop only catches up the bins closed meanwhile.
- :class:`Relocaliser` searches every segment of the atlas with those bins (lensd.maps.atlas
  .relocalise) on a thread of its own at a lowered priority, within a CPU budget
  (``atlas.cpu_budget_s``), and hands the loop the best segment; its state and progress go
  into the status message (``relocalisation``) and a ``"relocalised"`` map event.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Any, Callable

import numpy as np
import structlog

from lensd.core import chip as chipmod
from lensd.core.events import EVENT_DTYPE
from lensd.core.frontend import FrontEnd
from lensd.maps import pipeline
from lensd.maps.atlas import Relocalisation, relocalise

log = structlog.get_logger("lensd.atlas")

#: events kept per bin at most (a bounded memory whatever the scene): 2 M events ~ 24 MB
MAX_EVENTS = 2_000_000


class EventHistory:
    """The last ``bins`` bins of sensor events (device time), appended from the loop thread."""

    def __init__(self, bins: int, bin_us: int, max_events: int = MAX_EVENTS):
        self.bins, self.bin_us, self.max_events = int(bins), int(bin_us), int(max_events)
        self._chunks: list[np.ndarray] = []
        self._n = 0
        self._lock = threading.Lock()

    def __call__(self, ev: np.ndarray) -> None:
        if not len(ev):
            return
        with self._lock:
            self._chunks.append(np.asarray(ev, EVENT_DTYPE))
            self._n += len(ev)
            horizon = int(ev["t"][-1]) - (self.bins + 1) * self.bin_us
            while self._chunks and (int(self._chunks[0]["t"][-1]) < horizon or self._n - len(self._chunks[0]) >= self.max_events):
                self._n -= len(self._chunks.pop(0))

    def recent(self, end_us: int, n_bins: int) -> np.ndarray:
        """The events of the ``n_bins`` bins ending at ``end_us`` (a copy)."""
        with self._lock:
            chunks = list(self._chunks)
        if not chunks:
            return np.zeros(0, EVENT_DTYPE)
        ev = np.concatenate(chunks)
        lo = end_us - n_bins * self.bin_us
        return ev[(ev["t"] >= lo) & (ev["t"] < end_us)]

    def covers(self, end_us: int, n_bins: int) -> bool:
        with self._lock:
            return bool(self._chunks) and int(self._chunks[0]["t"][0]) <= end_us - n_bins * self.bin_us + self.bin_us


def host_scores(m, ev: np.ndarray, end_us: int, n_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Segment ``m`` on the host over the ``n_bins`` bins ending at ``end_us``: its single-bin
    scores (n_bins, places) and place-layer totals (n_bins,), as the chip would have given
    them (fresh membrane state at the first bin)."""
    front = FrontEnd.from_preprocessing(m.preprocessing)
    t, idx = front(ev)
    start = end_us - n_bins * m.preprocessing.bin_us
    counts = chipmod.run_events(m.chip, t - start, idx, n_bins, bin_us=m.preprocessing.bin_us).astype(np.float64)
    return pipeline.scores(m, counts, "chip"), counts.sum(axis=1)


class Warmer:
    """The incoming segment's host scores over the last L bins, computed off the loop thread.

    Warming is the software Speck over L bins of kept events for a whole segment (252 ms at
    L = 10 with 200 places, docs/long-routes.md): on the loop it would hold up the bin it
    runs in. :meth:`start` snapshots the kept events up to the bin just closed and runs
    :func:`host_scores` on a thread at a lowered priority; :meth:`take` hands the loop
    ``(end_us, scores, activity)`` once done, for the segment it was started for. The loop
    then swaps and fills the new matcher, catching up on its own thread only the bins that
    closed while the warming ran (:func:`catch_up`: usually none at one bin a second). One
    job at a time: starting another forgets the one before.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._key: Any = None
        self._result: tuple[int, np.ndarray, np.ndarray] | None = None
        self._thread: threading.Thread | None = None
        self.cpu_s = 0.0
        self.jobs = 0

    def pending(self, key: Any) -> bool:
        """A job for ``key`` was started and not yet taken."""
        with self._lock:
            return self._key == key

    def start(self, key: Any, m, history: EventHistory, end_us: int, n_bins: int) -> None:
        ev = history.recent(end_us, n_bins)
        with self._lock:
            self._key, self._result = key, None
        self.jobs += 1
        self._thread = threading.Thread(target=self._run, args=(key, m, ev, end_us, n_bins),
                                        name="lensd-warm", daemon=True)
        self._thread.start()

    def _run(self, key, m, ev, end_us, n_bins) -> None:
        try:  # below the loop (Linux: per thread)
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        except (AttributeError, OSError):
            pass
        c0 = time.thread_time()
        try:
            scores, act = host_scores(m, ev, end_us, n_bins)
        except Exception as e:  # noqa: BLE001 - a cold segment still localises, after L bins
            log.warning("warming the next segment failed: it warms up on the chip", error=f"{type(e).__name__}: {e}")
            scores = act = None
        with self._lock:
            self.cpu_s += time.thread_time() - c0
            if self._key == key:
                self._result = (end_us, scores, act)

    def take(self, key: Any) -> tuple[int, np.ndarray | None, np.ndarray | None] | None:
        """The finished job for ``key`` (once), or None while it runs or for another key."""
        with self._lock:
            if self._key != key or self._result is None:
                return None
            out, self._result, self._key = self._result, None, None
            return out

    def cancel(self) -> None:
        with self._lock:
            self._key, self._result = None, None

    def close(self, timeout: float = 10.0) -> None:
        """Forget the job and wait for its thread (one segment's warming: well under a second)."""
        self.cancel()
        if self._thread is not None:
            self._thread.join(timeout)


def catch_up(m, history: EventHistory, warm: tuple[int, np.ndarray, np.ndarray], end_us: int,
             length: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The last ``length`` bins' scores up to ``end_us`` from a warming that ended at
    ``warm[0]``: its rows, then the bins closed since (run here, fresh membrane state at
    the first of them). None when the warming is of no use (failed, or older than the
    window: then the caller warms afresh or not at all)."""
    w_end, scores, act = warm
    if scores is None:
        return None
    bin_us = m.preprocessing.bin_us
    k = (end_us - w_end) // bin_us
    if k < 0 or k >= length:
        return None
    if k == 0:
        return scores, act
    s2, a2 = host_scores(m, history.recent(end_us, k), end_us, k)
    return np.vstack([scores, s2])[-length:], np.concatenate([act, a2])[-length:]


class Relocaliser:
    """One search at a time, on its own thread (lowered priority), within a CPU budget.

    :meth:`start` snapshots the kept bins and searches every segment; :meth:`take` hands
    the loop the outcome once (a :class:`~lensd.maps.atlas.Relocalisation` with the winning
    segment's host scores for warming its matcher, and the end of their bins). :meth:`status`
    is the status field.
    """

    def __init__(self, on_progress: Callable[[dict[str, Any]], None] | None = None):
        self.state = "idle"  # idle | searching | found | not_found | unavailable
        self.reason: str | None = None
        self.progress: dict[str, Any] = {}
        self.searches = 0
        self.cpu_s = 0.0
        self.last_cpu_s = 0.0  # the last search's host CPU seconds
        self.t_done = -float("inf")  # time.monotonic() when it ended
        self._result: tuple[Relocalisation, Any, tuple | None, int] | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._on_progress = on_progress
        self._stopping = threading.Event()

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, atlas, history: EventHistory, end_us: int, n_bins: int, length: int, budget_s: float,
              why: str) -> bool:
        if self.busy:
            return False
        ev = history.recent(end_us, n_bins)
        self.state, self.reason = "searching", why
        self.progress = {"tried": 0, "of": len(atlas.segments), "bins": n_bins, "events": int(len(ev))}
        self.searches += 1
        self._thread = threading.Thread(target=self._run, args=(atlas, ev, end_us, n_bins, length, budget_s),
                                        name="lensd-relocalise", daemon=True)
        self._thread.start()
        return True

    def _run(self, atlas, ev, end_us, n_bins, length, budget_s) -> None:
        try:  # below the loop (Linux: per thread)
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 15)
        except (AttributeError, OSError):
            pass
        cache: dict[int, tuple] = {}

        def lazy(k):
            def f():
                out = host_scores(atlas.segments[k].map, ev, end_us, n_bins)
                cache[k] = out
                self.progress = dict(self.progress, tried=len(cache))
                if self._on_progress:
                    self._on_progress(self.status())
                return out
            return f

        try:
            got = relocalise([lazy(k) for k in range(len(atlas.segments))], None,
                             [s.map for s in atlas.segments], length, budget_s=budget_s, clock=time.thread_time,
                             stop=self._stopping.is_set)
        except Exception as e:  # noqa: BLE001 - a failed search must not stop the daemon
            log.exception("relocalisation failed")
            self.state, self.reason = "not_found", f"{type(e).__name__}: {e}"
            return
        self.cpu_s += got.cpu_s
        self.last_cpu_s, self.t_done = got.cpu_s, time.monotonic()
        self.progress = dict(self.progress, tried=got.tried, cpu_s=round(got.cpu_s, 4), done=got.done,
                             best_segment=got.segment, best_place=got.place,
                             best_score=None if got.segment is None else round(got.score, 4))
        with self._lock:
            self.state = "found" if got.segment is not None else "not_found"
            if got.segment is not None:
                self._result = (got, atlas, cache.get(got.segment), end_us)
        log.info("relocalisation done", segment=got.segment, place=got.place, tried=got.tried, of=got.of,
                 cpu_s=round(got.cpu_s, 3), budget_spent=not got.done)

    def take(self):
        with self._lock:
            out, self._result = self._result, None
        return out

    def close(self, timeout: float = 10.0) -> None:
        """Stop a search between two segments and wait for its thread: a process that exits
        with it inside native code (numpy, the software Speck) can abort instead of ending."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def status(self) -> dict[str, Any]:
        return {"state": self.state, "reason": self.reason, "searches": self.searches,
                "cpu_s": round(self.cpu_s, 4), **self.progress}
