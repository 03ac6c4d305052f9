"""One root for every error lensd raises on purpose, and the exit code each one means.

Callers that only need "lensd refused this, with a reason" catch :class:`LensdError`;
callers that need to tell kinds apart catch a subclass. Each class carries the process exit
code the command line uses for it (sysexits.h where one fits), so the one top-level
handler in :mod:`lensd.cli.main` maps an error to an exit code without a table of its own, and
``lensd --help`` and the README list the same codes from :data:`EXIT_CODES`.

A Python exception that is *not* a ``LensdError`` reaching the top is a bug in lensd: the
handler then prints one line naming it and exits 70 (``EX_SOFTWARE``), never a traceback
on a user's terminal unless ``LENSD_DEBUG=1``.
"""
from __future__ import annotations

EX_OK = 0
EX_FAILURE = 1  # the command ran and its answer is "no" (a refused push, a failed check)
EX_USAGE = 2  # bad command-line arguments or values
EX_DATAERR = 65  # an input file or payload is unusable (map, events, frames, .pth)
EX_UNAVAILABLE = 69  # a device, a daemon or an optional package is not there
EX_SOFTWARE = 70  # a bug in lensd: an exception that is not a LensdError
EX_CANTCREAT = 73  # an output file cannot be written
EX_CONFIG = 78  # the configuration is invalid
EX_INTERRUPTED = 130  # Ctrl-C

EXIT_CODES: dict[int, str] = {
    EX_OK: "success",
    EX_FAILURE: "the command ran and the answer is no (a push refused, a check that failed)",
    EX_USAGE: "bad command-line arguments or values (a malformed --connect endpoint too, for every command)",
    EX_DATAERR: "an input (map, event file, frames, .pth, payload) is unusable; the daemon: every map offered at start was refused",
    EX_UNAVAILABLE: "a device, a daemon, or an optional package is not available (every client of a daemon: "
                    "nothing answers, or the feature asked for is off there)",
    EX_SOFTWARE: "an internal error in lensd (please report it, with LENSD_DEBUG=1 output)",
    EX_CANTCREAT: "an output file or directory cannot be written",
    EX_CONFIG: "the configuration is invalid (systemd shows status=78/CONFIG and does not restart)",
    EX_INTERRUPTED: "interrupted (Ctrl-C)",
}


class LensdError(Exception):
    """Anything lensd refuses on purpose, with a reason a user can act on."""

    exit_code: int = EX_DATAERR


class UsageError(LensdError, ValueError):
    """A command-line argument or value that makes no sense (``--features 0``)."""

    exit_code = EX_USAGE


class DataError(LensdError, ValueError):
    """An input that cannot be used: the root of map, event, frame and payload errors."""

    exit_code = EX_DATAERR


class OutputError(LensdError, OSError):
    """An output that cannot be written (a missing directory, no permission)."""

    exit_code = EX_CANTCREAT


class UnavailableError(LensdError, RuntimeError):
    """Something lensd needs is not there: a device, a daemon, an optional package."""

    exit_code = EX_UNAVAILABLE


class MissingPackageError(UnavailableError, ImportError):
    """An optional extra is not installed; the message names the install command."""


def missing_package(what: str, package: str, extra: str | None = None, *, hint: str = "") -> MissingPackageError:
    """The one wording for "this needs an optional package": what, and how to get it."""
    how = f"pip install 'lensd[{extra}]'" if extra else f"pip install {package}"
    return MissingPackageError(f"{what} needs the optional package {package!r}: {how}" + (f" ({hint})" if hint else ""))


def describe(exc: BaseException, limit: int = 400) -> str:
    """``exc`` as one line of at most ``limit`` characters (for logs, replies and exits)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 1] + "…"
