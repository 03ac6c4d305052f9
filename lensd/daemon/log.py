"""Logging: JSON lines for the journal, a readable console for people.

Why JSON with a ``<N>`` prefix under systemd: journald stores each stdout line as one
entry and, when the line starts with ``<N>`` (syslog priority 0-7), takes N as the
entry's priority and strips it. So ``journalctl -p warning -u lensd`` works and the
stored message is a clean JSON object for ``journalctl -o cat | jq``.

Why stdlib logging underneath: foreign loggers end up in the same stream in the same
format. zenoh-python reports exceptions from Python callbacks on the stdlib logger
``zenoh.handlers``; without a handler, Python's last-resort handler would print them
to stderr as bare tracebacks. (zenoh's Rust-side logging is separate and goes to
stdout only if ``zenoh.init_log_from_env_or``/``try_init_log_from_env`` is called,
which lensd never does: see lensd/bus.py.)

Tracebacks never include local variables: they can hold map bytes or large arrays,
and they would put whatever a frame held into the journal.
"""
from __future__ import annotations

import json
import logging
import os
import sys
from typing import Any, TextIO

import structlog

SYSLOG_PRIORITY = {"debug": 7, "info": 6, "warning": 4, "warn": 4, "error": 3, "exception": 3, "critical": 2}
LEVELS = ("debug", "info", "warning", "error", "critical")


def under_journal(stream: TextIO) -> bool:
    """True when ``stream`` is connected to journald: systemd sets ``$JOURNAL_STREAM``
    to ``<device>:<inode>`` of the stream it hands the service; we compare."""
    js = os.environ.get("JOURNAL_STREAM", "")
    if not js:
        return False
    try:
        dev, ino = (int(x) for x in js.split(":", 1))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return st.st_dev == dev and st.st_ino == ino


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def choose_format(fmt: str, stream: TextIO) -> str:
    """``auto`` -> ``json`` under systemd or when not a terminal, else ``console``."""
    if fmt != "auto":
        return fmt
    if os.environ.get("JOURNAL_STREAM") or not _isatty(stream):
        return "json"
    return "console"


class JournalJSONRenderer:
    """Render an event dict as one JSON line, optionally prefixed with ``<N>``."""

    def __init__(self, priority_prefix: bool) -> None:
        self.priority_prefix = priority_prefix

    def __call__(self, logger: Any, method_name: str, event_dict: dict[str, Any]) -> str:
        level = str(event_dict.get("level", method_name)).lower()
        head: dict[str, Any] = {k: event_dict[k] for k in ("timestamp", "level", "logger", "event") if k in event_dict}
        ordered = {**head, **{k: v for k, v in event_dict.items() if k not in head}}
        line = json.dumps(ordered, default=repr, ensure_ascii=False)
        if self.priority_prefix:
            return f"<{SYSLOG_PRIORITY.get(level, 6)}>{line}"
        return line


def configure_logging(
    level: str = "info",
    fmt: str = "auto",
    *,
    stream: TextIO | None = None,
    priority_prefix: bool | None = None,
) -> None:
    """Set up structlog and the stdlib root logger to write to ``stream`` (stdout).

    ``fmt`` is ``auto``/``json``/``console``. ``priority_prefix`` (JSON only) defaults
    to whether the stream is the journal (:func:`under_journal`): a ``<N>`` prefix means
    something only to journald, and it would break ``lensd ... | jq`` anywhere else.
    Call once at start; calling again reconfigures.
    """
    stream = sys.stdout if stream is None else stream
    level = level.lower()
    if level not in LEVELS:
        raise ValueError(f"log level must be one of {', '.join(LEVELS)}, not {level!r}")
    fmt = choose_format(fmt, stream)
    if priority_prefix is None:
        priority_prefix = under_journal(stream)

    fmt_ts = "iso" if fmt == "json" else "%Y-%m-%d %H:%M:%S"
    shared: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt=fmt_ts, utc=fmt == "json", key="timestamp"),
    ]
    if fmt == "json":
        renderer: Any = JournalJSONRenderer(priority_prefix)
        exc: list[Any] = [
            structlog.processors.StackInfoRenderer(),
            structlog.processors.ExceptionRenderer(structlog.tracebacks.ExceptionDictTransformer(show_locals=False)),
        ]
    elif fmt == "console":
        renderer = structlog.dev.ConsoleRenderer(
            colors=_isatty(stream), exception_formatter=structlog.dev.plain_traceback
        )
        exc = [structlog.processors.StackInfoRenderer()]
    else:
        raise ValueError(f"log format must be auto, json or console, not {fmt!r}")

    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=shared + exc,
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, renderer],
    )
    handler = logging.StreamHandler(stream)
    handler.setFormatter(formatter)
    handler.set_name("lensd")
    root = logging.getLogger()
    for h in list(root.handlers):
        if h.get_name() == "lensd":
            root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level.upper())

    structlog.configure(
        processors=[structlog.stdlib.filter_by_level, *shared, *exc, structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )


def get_logger(name: str = "lensd") -> Any:
    """A structlog logger named ``name`` (the ``logger`` field of each line)."""
    return structlog.get_logger(name)
