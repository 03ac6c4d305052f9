"""The device interface: where output spikes come from. One small ABC, several backends.

The shape is python-can's ``BusABC``: the daemon and the command line only ever hold a
:class:`Device`; backends live in their own modules (:mod:`lensd.devices.sim`, the software
Speck2f; :mod:`lensd.devices.speck`, the devkit through samna) and are looked up by name in
:data:`lensd.devices.BACKENDS`, imported only when asked for, so a missing optional package
(samna) costs nothing until that backend is used.

Times are device microseconds. Every failure a backend reports is a :class:`DeviceError`:
:class:`DeviceLostError` when the device has gone (the daemon reports it and reopens),
:class:`DeviceMapError` when it cannot run a map (the swap is refused, the old map stays).
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from lensd.errors import UnavailableError

if TYPE_CHECKING:
    from lensd.config import Config
    from lensd.io.mapfile import PlaceMap

SPECK2F_POWER_TRACKS = ("io", "ram", "logic", "vddd", "vdda")


class DeviceError(UnavailableError):
    """The device cannot do what was asked (vanished, refused a map, bad source)."""


class DeviceLostError(DeviceError):
    """The device went away (unplugged, a backend error): reopen it when it is back."""


class DeviceMapError(DeviceError):
    """The device cannot run this map (size, fit, its own validator): refuse the swap."""


@dataclass
class PowerReading:
    """Watts per power track over the last period, and where the figures come from."""

    tracks: dict[str, float]
    source: str  # "speck" (measured on the chip) | "replay:<file>" | "model"

    @property
    def total_w(self) -> float:
        return float(sum(self.tracks.values()))


class Device(abc.ABC):
    """One place-recognition device. Not thread-safe: the daemon's loop thread owns it."""

    #: the backend name, as in the configuration (``device.backend``)
    backend: str = "none"

    @classmethod
    @abc.abstractmethod
    def open(cls, cfg: "Config") -> "Device":
        """Open the device the configuration describes; raise :class:`DeviceError` if it
        is not there."""

    @abc.abstractmethod
    def load_map(self, m: "PlaceMap") -> None:
        """Configure the network of ``m``; state restarts from zero. Raise
        :class:`DeviceMapError` if it cannot run it (the previous map then stays loaded
        where the device can keep it)."""

    @abc.abstractmethod
    def read(self, timeout_s: float) -> tuple[np.ndarray, int]:
        """Output spikes (``SPIKE_DTYPE``) that arrived, and the watermark: every spike up
        to that device time has been delivered. Waits at most ``timeout_s``."""

    @property
    def clock_rate(self) -> float:
        """Device µs per wall-clock µs: 1 for a chip (its clock is real time); the software
        Speck's runs at its ``speed``. Used to put wall-clock stamps on the device clock."""
        return 1.0

    @property
    def finished(self) -> bool:
        """A recording that has played to its end (never true for a live chip)."""
        return False

    def power(self) -> PowerReading | None:
        """Mean power per track since the last call, or None where the device has none."""
        return None

    def info(self) -> dict[str, Any]:
        """``backend``, ``name`` and ``detail`` strings for status messages."""
        return {"backend": self.backend, "name": self.backend, "detail": ""}

    def stats(self) -> dict[str, int]:
        """Device-lifetime counters: ``input_events``, ``output_spikes``."""
        return {"input_events": 0, "output_spikes": 0}

    def set_event_tap(self, tap: Callable[[np.ndarray], None] | None) -> None:
        """Hand every DVS sensor event the device sees (``lensd.core.events.EVENT_DTYPE``, device
        time, before the front end) to ``tap`` as it arrives, from the loop thread; ``None``
        stops. This is what recording a route (teach) uses. Backends that cannot see raw
        events keep this default."""
        raise DeviceError(f"the {self.backend} device cannot hand out its sensor events")

    def close(self) -> None:
        """Release the device; idempotent."""
