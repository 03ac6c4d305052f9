"""The daemon's ROS 2 hook: one :class:`lensd.daemon.output.Output` that feeds :mod:`lensd.ros.formats`.

The daemon adds it when ``[ros] enabled`` (after the pose track's output, whose pose it reads):

- ``on_bus``: the ROS publishers and liveliness tokens are declared on the daemon's own
  session — or, without rosbags, the output stays off, logs why once, and the status
  message's ``ros`` field says why;
- ``on_estimate`` (per bin): that bin's pose, asked of ``pose_source``, as a
  PoseWithCovarianceStamped stamped with the wall clock at the bin's close (nothing while
  the track is lost, nothing without a pose source);
- ``on_estimate`` also publishes the bin's place estimate as vision_msgs/Classification
  (``ros.place_topic``);
- ``on_status`` (every status period and each state change): the DiagnosticArray;
- ``ros.initialpose_topic`` (RViz's "2D Pose Estimate"): each PoseWithCovarianceStamped
  re-seeds the pose track (:func:`lensd.core.track.seed_from_pose`) at the next bin; one in
  another frame than ``ros.frame_id``, further than ``ros.initialpose_max_m`` from the
  route, or for a map without positions is refused with a log line and a WARN diagnostics
  message at once.

``pose_source(estimate)`` is the one connection to the pose track: it returns the
``lensd.pose/1`` body of the estimate's bin (see :meth:`lensd.ros.formats.PoseInput.from_pose_body`)
or None. :func:`pose_source_from` builds it from the daemon's outputs: it reads the output
named ``"track"`` (the pose track's daemon output), its ``last`` pose's ``body()``, and only
when that pose is of the same bin (``last.t`` = the bin's end in seconds of device time).
"""
from __future__ import annotations

import time
from typing import Any, Callable, Mapping, Sequence

import structlog

from lensd.config import Config, RosConfig
from lensd.daemon.output import Output
from lensd.ros import formats as ros

log = structlog.get_logger("lensd.ros")

PoseSource = Callable[[Any], "Mapping[str, Any] | None"]


def pose_source_from(outputs: Sequence[Any], name: str = "track") -> PoseSource:
    """A pose source reading the daemon output called ``name`` at each call (the list is read
    then, so the order the outputs were added in does not matter for finding it). That output
    must run before the ROS output in the list: a pose from an earlier bin is not published."""

    def source(est: Any) -> Mapping[str, Any] | None:
        out = next((o for o in outputs if getattr(o, "name", None) == name), None)
        last = getattr(out, "last", None)
        if last is None:
            return None
        t = getattr(last, "t", None)
        if t is not None and est is not None and abs(float(t) - est.bin_end_us / 1e6) > 1e-6:
            return None  # not this bin's pose
        body = last.body() if callable(getattr(last, "body", None)) else last
        return body if isinstance(body, Mapping) else None

    return source


class RosOutput(Output):
    name = "ros"

    def __init__(self, cfg: RosConfig, robot_id: str, *, pose_source: PoseSource | None = None,
                 loader: Callable[[str], Any] = ros.load_typestore, env: Mapping[str, str] | None = None,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.cfg = cfg
        self.robot_id = robot_id
        self.pose_source = pose_source
        self._loader = loader
        self._env = env
        self._clock_ns = clock_ns
        self.publisher: ros.RosPublisher | None = None
        self._entry: dict[str, Any] = ros.disabled_status(None)
        self.no_pose_bins = 0  # bins for which the pose source had nothing (no track, or not this bin's)
        self.track_output: Any = None  # the pose track's daemon output, re-seeded by /initialpose
        self.initialpose_refused = 0
        self.initialpose_last: str | None = None
        self._last_status: dict[str, Any] | None = None

    @classmethod
    def for_daemon(cls, cfg: Config, outputs: Sequence[Any]) -> RosOutput:
        """The daemon's ROS output: the pose from the output named ``"track"`` when there is
        one among ``outputs`` (it must come first), else diagnostics only."""
        track_out = next((o for o in outputs if getattr(o, "name", None) == "track"), None)
        out = cls(cfg.ros, cfg.robot_id, pose_source=pose_source_from(outputs) if track_out is not None else None)
        out.track_output = track_out
        return out

    def on_bus(self, bus: Any) -> None:
        self.publisher, self._entry = ros.open_output(bus, self.cfg, self.robot_id, loader=self._loader, env=self._env)
        if self.publisher is not None and self.pose_source is None:
            log.warning("ROS 2 output: no pose source, so no pose on the ROS topic (diagnostics only)",
                        topic=self.publisher.plan.pose.topic)
        if self.publisher is not None and self.publisher.plan.initialpose is not None:
            self.publisher.subscribe_initialpose(self.on_initialpose, self._bad_initialpose)

    # -- /initialpose (zenoh's thread) ----------------------------------------------------------

    def _refuse(self, why: str, **fields: Any) -> None:
        self.initialpose_refused += 1
        self.initialpose_last = f"refused: {why}"
        log.warning("initial pose refused", reason=why, **fields)
        if self.publisher is not None:
            self.publisher.publish_diagnostics(self._last_status or {}, self._clock_ns(),
                                               note=(ros.LEVEL_WARN, f"initial pose refused: {why}"))

    def _bad_initialpose(self, key: str, why: str) -> None:
        self._refuse(f"not a usable PoseWithCovarianceStamped ({why})", key=key)

    def on_initialpose(self, pose: ros.InitialPose) -> None:
        """Re-seed the pose track at the nearest route position (applied at the next bin)."""
        from lensd.core import track

        tracker = getattr(self.track_output, "tracker", None)
        if tracker is None:
            self._refuse("no pose track (track.enabled, filterpy, a map)")
            return
        if pose.frame_id != self.cfg.frame_id:
            self._refuse(f"frame {pose.frame_id!r} is not the map's frame {self.cfg.frame_id!r} (no tf lookups)")
            return
        try:
            seed = track.seed_from_pose(tracker.route, pose.x, pose.y, pose.cov_xy, self.cfg.initialpose_max_m)
        except track.SeedRefused as e:
            self._refuse(str(e), x=pose.x, y=pose.y)
            return
        tracker.request_seed(seed)
        self.initialpose_last = (f"seeded at place {seed.place:.1f} ({seed.s:.2f} m along the route, "
                                 f"{seed.distance_m:.2f} m from the pose, sigma {seed.var_s ** 0.5:.2f} m)")
        log.info("initial pose: track re-seeded", x=pose.x, y=pose.y, place=round(seed.place, 2),
                 along_m=round(seed.s, 3), distance_m=round(seed.distance_m, 3), sigma_m=round(seed.var_s ** 0.5, 3))

    # -- per bin ---------------------------------------------------------------------------------

    def on_estimate(self, est: Any, loaded: Any) -> None:
        if self.publisher is None:
            return
        stamp_ns = self._clock_ns()  # the bin was closed just now: its end in wall-clock time
        if self.publisher.plan.place is not None:
            self.publisher.publish_place(est.body(), stamp_ns)
        if self.pose_source is None:
            return
        body = self.pose_source(est)
        if body is None:
            self.no_pose_bins += 1
            return
        self.publisher.publish_pose(ros.PoseInput.from_pose_body(body, stamp_ns))

    def on_status(self, status: dict[str, Any]) -> None:
        self._last_status = status
        if self.publisher is not None:
            self.publisher.publish_diagnostics(status, self._clock_ns())

    def on_config(self, cfg: Config) -> None:
        if cfg.ros != self.cfg:
            log.warning("[ros] settings changed: they apply on restart")

    def status(self) -> dict[str, Any]:
        """The status message's ``ros`` field (docs/protocol.md)."""
        if self.publisher is None:
            return dict(self._entry)
        entry = self.publisher.describe()
        entry["pose_source"] = self.pose_source is not None
        entry["no_pose_bins"] = self.no_pose_bins
        entry["initialpose_refused"] = self.initialpose_refused
        entry["initialpose_last"] = self.initialpose_last
        return entry

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.undeclare()
