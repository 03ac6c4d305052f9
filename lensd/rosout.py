"""The daemon's ROS 2 hook: one :class:`lensd.daemon.Output` that feeds :mod:`lensd.ros`.

- on the bus opening: the ROS publishers and liveliness tokens are declared on the daemon's
  own session (or, without rosbags, the output stays off, logs why once, and the status
  says why under ``ros``);
- per bin (``on_estimate``): the pose of that bin, asked of ``pose_source``, as a
  PoseWithCovarianceStamped stamped with the wall clock at the bin's close (nothing while
  the track is lost, nothing without a pose source);
- per status (``on_status``, every status period and each state change): the DiagnosticArray.

``pose_source`` is the one connection to the pose track: a callable, called once per bin
after every output's ``on_estimate`` that comes before this one, returning that bin's
``lensd.pose/1`` body (see :meth:`lensd.ros.PoseInput.from_pose_body`) or None. Put the track
output before the ROS output and hand in e.g. ``lambda: track.latest``.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Mapping

import structlog

from lensd import ros
from lensd.config import Config, RosConfig
from lensd.daemon import Output

log = structlog.get_logger("lensd.ros")

PoseSource = Callable[[], "Mapping[str, Any] | None"]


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

    def on_bus(self, bus: Any) -> None:
        self.publisher, self._entry = ros.open_output(bus, self.cfg, self.robot_id, loader=self._loader, env=self._env)
        if self.publisher is not None and self.pose_source is None:
            log.warning("ROS 2 output: no pose track, so no pose on the ROS topic (diagnostics only)",
                        topic=self.publisher.plan.pose.topic)

    def on_estimate(self, est: Any, loaded: Any) -> None:
        if self.publisher is None or self.pose_source is None:
            return
        stamp_ns = self._clock_ns()  # the bin was closed just now: its end in wall-clock time
        body = self.pose_source()
        if body is None:
            return
        self.publisher.publish_pose(ros.PoseInput.from_pose_body(body, stamp_ns))

    def on_status(self, status: dict[str, Any]) -> None:
        if self.publisher is not None:
            self.publisher.publish_diagnostics(status, self._clock_ns())

    def on_config(self, cfg: Config) -> None:
        if cfg.ros != self.cfg:
            log.warning("[ros] settings changed: they apply on restart")

    def status(self) -> dict[str, Any]:
        entry = self.publisher.describe() if self.publisher is not None else dict(self._entry)
        if self.publisher is not None:
            entry["pose_source"] = self.pose_source is not None
        return {"ros": entry}

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.undeclare()


def daemon_outputs(cfg: Config, *, pose_source: PoseSource | None = None) -> list[Output]:
    """The ROS output for ``cfg`` when ``[ros] enabled`` (else none): what ``lensd run`` hands the Daemon."""
    return [RosOutput(cfg.ros, cfg.robot_id, pose_source=pose_source)] if cfg.ros.enabled else []
