"""systemd's notify protocol (sd_notify(3)), spoken directly on ``$NOTIFY_SOCKET``.

Why not libsystemd or a PyPI wrapper: the protocol is one AF_UNIX datagram of
``KEY=value`` lines, and a dependency with C bindings is a poor trade for that. Every
call is a no-op when ``$NOTIFY_SOCKET`` is unset (running by hand, in tests, under
Type=simple), so the daemon calls these unconditionally.

The unit (systemd/lensd.service) is expected to be ``Type=notify-reload`` (or
``notify``) with ``WatchdogSec=``: the daemon sends :func:`ready` once the device,
the map and the bus are up, :func:`watchdog` every :func:`watchdog_interval_s` from
its main loop (so a wedged loop gets the service restarted), :func:`reloading` then
:func:`ready` around a reload, and :func:`stopping` on the way out.

A failure to send never raises: a notify problem must not take the daemon down.
"""
from __future__ import annotations

import os
import socket
import time

import structlog

_log = structlog.get_logger("lensd.sdnotify")


def _address() -> str | None:
    path = os.environ.get("NOTIFY_SOCKET", "")
    if not path:
        return None
    if path.startswith("@"):  # abstract namespace: leading NUL instead of '@'
        return "\0" + path[1:]
    return path


def notify_text(text: str) -> bool:
    """Send raw notify text (``"READY=1\\nSTATUS=..."``). True if it was sent."""
    addr = _address()
    if addr is None:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(addr)
            sock.sendall(text.encode("utf-8"))
    except OSError as exc:
        _log.debug("sd_notify failed", error=str(exc), socket=os.environ.get("NOTIFY_SOCKET"))
        return False
    return True


def notify(**fields: object) -> bool:
    """Send ``KEY=value`` fields, e.g. ``notify(READY=1, STATUS="running")``.

    Values are str()-ed; newlines in a value would start a new field, so they are
    replaced by spaces. Returns True if a datagram was sent.
    """
    lines = []
    for k, v in fields.items():
        value = str(v).replace("\n", " ")
        lines.append(f"{k}={value}")
    return notify_text("\n".join(lines) + "\n") if lines else False


def ready(status: str | None = None) -> bool:
    """Start-up (or a reload) is complete."""
    return notify(READY=1, STATUS=status) if status is not None else notify(READY=1)


def status(text: str) -> bool:
    """Free-form status shown by ``systemctl status``."""
    return notify(STATUS=text)


def watchdog() -> bool:
    """Keep-alive ping; due every :func:`watchdog_interval_s` seconds."""
    return notify(WATCHDOG=1)


def reloading(status: str | None = None) -> bool:
    """A reload has begun (Type=notify-reload); follow with :func:`ready` when done.

    systemd wants ``MONOTONIC_USEC`` (CLOCK_MONOTONIC, which is what Python's
    ``time.monotonic`` reads on Linux) with it, to match the reload request.
    """
    fields: dict[str, object] = {"RELOADING": 1, "MONOTONIC_USEC": time.monotonic_ns() // 1000}
    if status is not None:
        fields["STATUS"] = status
    return notify(**fields)


def stopping(status: str | None = None) -> bool:
    """Shutdown has begun."""
    return notify(STOPPING=1, STATUS=status) if status is not None else notify(STOPPING=1)


def extend_timeout(seconds: float) -> bool:
    """Ask for more time before the start (or stop) timeout, e.g. while a Speck2f boots."""
    return notify(EXTEND_TIMEOUT_USEC=int(seconds * 1_000_000))


def watchdog_interval_s() -> float | None:
    """Half of ``$WATCHDOG_USEC`` in seconds (sd_watchdog_enabled(3) advises pinging at
    half the timeout), or None if the watchdog is off or meant for another process."""
    usec = os.environ.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    pid = os.environ.get("WATCHDOG_PID", "")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    return value / 2 / 1_000_000
