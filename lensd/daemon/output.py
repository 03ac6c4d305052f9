"""The daemon's output interface: what every consumer of its bins implements.

The loop calls each output's hooks in turn on its own thread (the pose track, ROS 2, the
teacher); an output overrides what it needs. Like python-can's ``Listener``, an output
knows nothing of the loop, only of what it is handed.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lensd.config import Config
    from lensd.daemon.localiser import Estimate, LoadedMap


class Output:
    """Something the daemon feeds every bin, status and map change (the pose track, ROS).

    Subclasses override what they need. Each call runs on the loop thread and must be
    quick; an exception is logged and counted, never stops localisation.
    """

    name = "output"

    def on_map(self, loaded: LoadedMap) -> None:
        """A map was swapped in (also the first one)."""

    def on_estimate(self, est: Estimate, loaded: LoadedMap) -> None:
        """One bin's estimate has been published."""

    def on_status(self, status: dict[str, Any]) -> None:
        """A status body has been published."""

    def on_config(self, cfg: Config) -> None:
        """The configuration was reloaded (SIGHUP)."""

    def on_bus(self, bus) -> None:
        """The bus is open: declare publishers on it."""

    def status(self) -> dict[str, Any] | None:
        """A field for the status message, under the output's ``name`` (None: none)."""
        return None

    def close(self) -> None:
        """The daemon stops."""
