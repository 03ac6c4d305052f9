"""Devices: the :class:`Device` interface and a table of backends, looked up by name.

``BACKENDS`` maps a ``device.backend`` name to ``"module:Class"``; the module is imported
only when that backend is asked for, so the ``speck`` backend's optional ``samna`` costs
nothing on a machine without a devkit. ``auto`` is resolved by :func:`choose_backend`.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from lensd.devices.base import (
    SPECK2F_POWER_TRACKS,
    Device,
    DeviceError,
    DeviceLostError,
    DeviceMapError,
    PowerReading,
)

if TYPE_CHECKING:
    from lensd.config import Config

__all__ = [
    "BACKENDS", "SPECK2F_POWER_TRACKS", "Device", "DeviceError", "DeviceLostError", "DeviceMapError",
    "PowerReading", "backend_class", "choose_backend", "open_device",
]

#: backend name -> "module:Class"
BACKENDS: dict[str, str] = {
    "sim": "lensd.devices.sim:SimDevice",
    "speck": "lensd.devices.speck:SpeckDevice",
}


def backend_class(name: str) -> type[Device]:
    """The :class:`Device` subclass for backend ``name``; DeviceError if it cannot load."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise DeviceError(f"unknown device backend {name!r}; known: {', '.join(sorted(BACKENDS))}") from None
    module, _, cls = target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise DeviceError(f"the {name} backend is not available in this install: {e}") from None
    return getattr(mod, cls)


def choose_backend(cfg: "Config") -> tuple[str, str]:
    """Resolve ``device.backend``: (backend name, why it was chosen)."""
    name = cfg.device.backend
    if name != "auto":
        return name, "configured"
    try:
        from lensd.devices import discovery
    except ImportError:
        return "sim", "auto: no speck backend in this install"
    return discovery.choose_auto(cfg)


def open_device(cfg: "Config") -> Device:
    """Open the configured device (the daemon's default device factory)."""
    name, why = choose_backend(cfg)
    import structlog

    structlog.get_logger("lensd.devices").info("device backend chosen", backend=name, configured=cfg.device.backend,
                                               reason=why)
    return backend_class(name).open(cfg)
