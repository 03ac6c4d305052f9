"""The daemon's ROS 2 hook: one :class:`lensd.daemon.output.Output` that feeds :mod:`lensd.ros.formats`.

The daemon adds it when ``[ros] enabled`` (after the pose track's output, whose pose it reads):

- ``on_bus``: the ROS publishers and liveliness tokens are declared on the daemon's own
  session — or, without rosbags, the output stays off, logs why once, and the status
  message's ``ros`` field says why;
- ``on_estimate`` (per bin): that bin's pose, asked of ``pose_source``, as a
  PoseWithCovarianceStamped stamped with the wall clock at the bin's close (nothing while
  the track is lost, nothing without a pose source);
- ``on_status`` (every status period and each state change): the DiagnosticArray.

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

    @classmethod
    def for_daemon(cls, cfg: Config, outputs: Sequence[Any]) -> RosOutput:
        """The daemon's ROS output: the pose from the output named ``"track"`` when there is
        one among ``outputs`` (it must come first), else diagnostics only."""
        has_track = any(getattr(o, "name", None) == "track" for o in outputs)
        return cls(cfg.ros, cfg.robot_id, pose_source=pose_source_from(outputs) if has_track else None)

    def on_bus(self, bus: Any) -> None:
        self.publisher, self._entry = ros.open_output(bus, self.cfg, self.robot_id, loader=self._loader, env=self._env)
        if self.publisher is not None and self.pose_source is None:
            log.warning("ROS 2 output: no pose source, so no pose on the ROS topic (diagnostics only)",
                        topic=self.publisher.plan.pose.topic)

    def on_estimate(self, est: Any, loaded: Any) -> None:
        if self.publisher is None or self.pose_source is None:
            return
        stamp_ns = self._clock_ns()  # the bin was closed just now: its end in wall-clock time
        body = self.pose_source(est)
        if body is None:
            self.no_pose_bins += 1
            return
        self.publisher.publish_pose(ros.PoseInput.from_pose_body(body, stamp_ns))

    def on_status(self, status: dict[str, Any]) -> None:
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
        return entry

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.undeclare()
