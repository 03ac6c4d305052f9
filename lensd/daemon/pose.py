"""The daemon's pose publisher: the pose track (lensd.track) as a daemon Output.

Fed every bin's :class:`~lensd.daemon.localiser.Estimate`, it publishes one ``lensd.pose/1`` on
``<prefix>/<robot>/pose`` per bin (the bus's latest-value queryable answers late joiners).
A map swap starts a new track on the new map's route (``initialising``); SIGHUP hands it
the new noise settings. Without filterpy (the ``track`` extra) it publishes nothing, logs
one line at start and reports why in the status message's ``track`` field.
"""
from __future__ import annotations

from typing import Any, Callable

import structlog

from lensd.bus import protocol
from lensd.config import Config
from lensd.core import track
from lensd.daemon.output import Output
from lensd.errors import MissingPackageError, describe

log = structlog.get_logger("lensd.pose")


class PoseOutput(Output):
    """The daemon output that tracks and publishes the pose.

    ``load_filter`` returns the Kalman filter factory or raises MissingPackageError (the
    default imports filterpy); tests hand in its absence this way.
    """

    name = "track"

    def __init__(self, cfg: Config, load_filter: Callable[[], track.KalmanFactory] = track.filterpy_factory):
        self.settings = track.TrackSettings.from_config(cfg.track)
        self.reason: str | None = None
        self.factory = None
        try:
            self.factory = load_filter()
        except MissingPackageError as e:
            self.reason = f"pose off: {describe(e)}"
            log.warning("track.enabled is set, but the pose track is off", reason=describe(e))
        self.pub = None
        self.tracker: track.Tracker | None = None
        self.map_id: str | None = None
        self.last: track.Pose | None = None

    def on_bus(self, bus) -> None:
        if self.factory is not None:
            self.pub = bus.publisher(protocol.KEY_POSE, protocol.SCHEMA_POSE)

    def on_map(self, loaded) -> None:
        self.map_id = loaded.map_id
        self.last = None
        if self.factory is not None:
            self.tracker = track.Tracker(track.Route.from_map(loaded.map), self.settings, kalman_factory=self.factory)

    def on_estimate(self, est, loaded) -> None:
        if self.tracker is None or self.pub is None:
            return
        if loaded is not None and loaded.map_id != self.map_id:  # a swap we were not told of
            self.on_map(loaded)
        t = est.bin_end_us / 1e6
        if self.last is not None and t <= self.last.t:  # the device clock started again (a reopened device)
            self.tracker.reset()
        if est.place is None:
            pose = self.tracker.update(t, None, spikes=est.spikes)
        else:
            pose = self.tracker.update(t, est.place, score=est.score, margin=est.margin, spikes=est.spikes,
                                       bins=est.bins_seen, top_k=est.top_k)
        self.last = pose
        self.pub.put(protocol.pose_body(**pose.body(), map_id=self.map_id, bin=est.bin))

    def on_config(self, cfg: Config) -> None:
        settings = track.TrackSettings.from_config(cfg.track)
        if settings != self.settings:
            self.settings = settings
            if self.tracker is not None:
                self.tracker.configure(settings)
            log.info("pose track settings changed", **{k: getattr(settings, k) for k in settings.__dataclass_fields__})
        if not cfg.track.enabled:
            log.warning("track.enabled was turned off: takes effect on restart")

    def status(self) -> dict[str, Any]:
        """The status message's ``track`` field."""
        st = self.settings
        return {"enabled": True, "status": None if self.last is None else self.last.status, "reason": self.reason,
                "process_noise": st.process_noise, "measurement_noise": st.measurement_noise,
                "gate_sigma": st.gate_sigma, "lost_after_s": st.lost_after_s}
