"""What every ``lensd`` command shares: the one error handler, the parser's shape and help
format, option value checks (refused with exit 2 at parse time), the bus-client option group,
and the progress line.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from lensd.cli.text import printable
from lensd.errors import EX_INTERRUPTED, EX_SOFTWARE, EX_USAGE, EXIT_CODES, LensdError, OutputError, describe


def _progress_wanted(stream) -> bool:
    """Progress only for a person watching: a terminal, not a pipe, a file or the journal."""
    if os.environ.get("JOURNAL_STREAM") or os.environ.get("LENSD_NO_PROGRESS"):
        return False
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class Progress:
    """Progress of a long step on stderr: a bar (``__call__(done, total, what)``) or a
    counted status line (:meth:`stage`), redrawn in place on one line. Nothing at all
    unless stderr is a terminal (or ``enabled=True``): a pipe, a log file and systemd's
    journal get no progress noise."""

    def __init__(self, enabled: bool | None = None, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = _progress_wanted(self.stream) if enabled is None else enabled
        self._last = 0.0
        self._open = False  # a line is drawn and not yet ended

    def _write(self, text: str, end: bool) -> None:
        cols = shutil.get_terminal_size((80, 24)).columns
        self.stream.write("\r" + text[: max(10, cols - 1)] + "\x1b[K" + ("\n" if end else ""))
        self.stream.flush()
        self._open = not end

    def __call__(self, done: int, total: int, what: str = "") -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if done < total and now - self._last < 0.1:
            return
        self._last = now
        width = 30
        k = int(width * done / max(total, 1))
        self._write(f"{what:8s} [{'#' * k}{'.' * (width - k)}] {done}/{total}", done >= total)

    def stage(self, index: int, total: int, what: str) -> None:
        """``[index/total] what`` — for steps that have no count of their own."""
        if self.enabled:
            self._write(f"[{index}/{total}] {what}", False)

    def status(self, text: str) -> None:
        """One status line of a step that runs until stopped (``lensd record``)."""
        if self.enabled:
            self._write(text, False)

    def done(self) -> None:
        """Erase an unfinished line (before the step's own output)."""
        if self.enabled and self._open:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._open = False


def fail(msg: str, code: int = EX_USAGE) -> int:
    print(f"lensd: {printable(msg)}", file=sys.stderr)
    return code


# --- option values: checked at parse time, refused with exit 2 and one line ---------------------

def int_at_least(lo: int, what: str = "an integer"):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{text} is too small: must be an integer >= {lo}")
        return v
    parse.__name__ = f"integer >= {lo}"
    return parse


def number_at_least(lo: float, *, strict: bool = False):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not np.isfinite(v) or v < lo or (strict and v == lo):
            raise argparse.ArgumentTypeError(f"{text} is out of range: must be a number {'>' if strict else '>='} {lo:g}")
        return v
    parse.__name__ = "number"
    return parse


def feature_count(text: str):
    if text == "auto":
        return text
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither 'auto' nor an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text}: a map needs at least 1 feature neuron")
    return v


def existing_parent(p: Path) -> Path:
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{str(p)!r}: directory {str(parent)!r} does not exist"
                                         + (" (it is a file)" if parent.exists() else ""))
    return parent


def out_file(text: str) -> str:
    """An output file: its directory must exist (lensd does not invent directories), and
    it must not be a directory itself."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file name")
    existing_parent(p)
    return text


def out_dir(text: str) -> str:
    """An output directory: an existing one, or a new one in an existing directory."""
    p = Path(text)
    if p.exists():
        if not p.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory")
        return text
    existing_parent(p)
    return text


def out_prefix(text: str) -> str:
    """A file-name prefix (``out/sim`` -> ``out/sim.lens.npy``): its directory must exist."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file-name prefix inside it ({text.rstrip('/')}/sim)")
    existing_parent(p)
    return text


def atlas_path(out: str) -> str:
    """Where an atlas goes when --out names a map: the same name with .lensatlas."""
    from lensd.io.atlas import SUFFIX

    p = Path(out)
    return str(p if p.suffix == SUFFIX else p.with_suffix(SUFFIX))


def save_output(what: str, path, write) -> None:
    try:
        write()
    except OSError as e:
        raise OutputError(f"cannot write {what} {str(path)!r}: {e.strerror or e}") from None


# --- parser -------------------------------------------------------------------------------

def exit_codes_text() -> str:
    """The exit statuses, for every command's --help (from lensd.errors.EXIT_CODES)."""
    return "exit status:\n" + "\n".join(f"  {code:<4d}{text}" for code, text in EXIT_CODES.items())


class HelpFormatter(argparse.HelpFormatter):
    """Descriptions wrapped by paragraph, the exit-status epilog as written; every
    option's default shown, unless it has none worth showing (None, False, empty) or its
    help already says it."""

    def _fill_text(self, text, width, indent):
        if text.startswith("exit status:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return "\n\n".join(super(HelpFormatter, self)._fill_text(par, width, indent) for par in text.split("\n\n"))

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or "default" in text.lower() or action.default in (None, False, [], "", argparse.SUPPRESS):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


class Parser(argparse.ArgumentParser):
    """argparse with lensd's error shape: one line (what is wrong, where to look), exit 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        kwargs.setdefault("epilog", exit_codes_text())
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(EX_USAGE, printable(f"{self.prog}: {message} (see '{self.prog} --help')") + "\n")


def command(sub, name: str, summary: str, description: str | None = None, **kw) -> argparse.ArgumentParser:
    """Add a subcommand with a one-line ``summary`` (in ``lensd --help``) and a
    ``description`` (in ``lensd NAME --help``); every command shows the exit codes."""
    return sub.add_parser(name, help=summary, description=description or summary[:1].upper() + summary[1:] + ".", **kw)



def add_truth_arguments(p: argparse.ArgumentParser) -> None:
    """``--ground-truth``, ``--tolerance`` and ``--tolerance-mode``: how a frame query's
    answers are scored (``eval``, ``map choose``)."""
    p.add_argument("--ground-truth", metavar="GT.npy",
                   help="(queries x references) matrix, non-zero where a query was taken at a reference place")
    p.add_argument("--tolerance", type=int_at_least(0), default=3, metavar="PLACES",
                   help="a match within this many places of a true one counts as correct")
    p.add_argument("--tolerance-mode", choices=("strict", "square"), default="strict",
                   help="strict: within the tolerance of the query's own true places; square: the original "
                        "LENS code's 2-D dilation (also a neighbouring query's)")


def add_config_argument(p: argparse.ArgumentParser, uses: str) -> None:
    """``--config FILE``: the lensd.toml a command takes ``uses`` from."""
    p.add_argument("--config", metavar="FILE", default=None, help=f"a lensd.toml: {uses}")


def endpoint(text: str) -> str:
    """A zenoh endpoint (``tcp/HOST:PORT``...): a malformed one is a usage error (exit 2)
    at parse time, the same for every command that connects."""
    from lensd.config import endpoint_problem

    problem = endpoint_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(f"{text!r} {problem}")
    return text


FEATURE_NAMES = {"teach": ("teach", "map.allow_teach", "--allow-teach", "use map/teach"),
                 "remote_load": ("remote map loading", "map.allow_remote_load", "--allow-remote-load",
                                 "load maps (map_loaders, map_loader_certs)")}


def unavailable(bus, prefix: str, robot: str, feature: str, where: str, timeout: float = 2.0) -> int:
    """The one answer when a daemon's feature query got no reply (exit 69, EX_UNAVAILABLE):
    its status tells "the feature is off there" from "nothing answers there"."""
    from lensd.bus import protocol
    from lensd.errors import EX_UNAVAILABLE

    name, key, flag, may = FEATURE_NAMES[feature]
    status = None
    try:
        for r in bus.get(protocol.key(prefix, robot, protocol.KEY_STATUS), timeout=timeout):
            if r.ok:
                status = r.decode(protocol.SCHEMA_STATUS)
                break
    except Exception:  # noqa: BLE001 - a status that cannot be read says nothing either way
        status = None
    if status is None:
        return fail(f"no reply from {robot} at {where}: is the daemon running there, with {key} on, and does "
                    f"its zenoh.access let you {may}?", EX_UNAVAILABLE)
    on = (status.get("features") or {}).get(feature)
    if on is False:
        return fail(f"{name} is off on {robot} ({key} = false; start it with {flag})", EX_UNAVAILABLE)
    return fail(f"{robot} is up but did not answer its {name} query in time" + (
        "" if on else " (an older lensd: is " + key + " on?)") + f"; does its zenoh.access let you {may}?", EX_UNAVAILABLE)


def add_connect_argument(p: argparse.ArgumentParser, what: str | None = None) -> None:
    """``--connect ENDPOINT`` (repeatable); ``what`` says which endpoint and its default."""
    from lensd.config import DEFAULT_LISTEN

    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", type=endpoint,
                   help=what or f"the daemon's zenoh endpoint, repeatable (default: {DEFAULT_LISTEN}, the daemon's default)")


def add_client_arguments(p: argparse.ArgumentParser, *, scout: bool = True) -> None:
    """The options of every client of a daemon on the bus: where to connect, the
    configuration whose ``[zenoh]`` section (connect, tls, auth, key_prefix) it uses, and
    (``scout``) multicast scouting and the key prefix."""
    add_connect_argument(p)
    if scout:
        p.add_argument("--scout", action="store_true", help="find robots by multicast scouting (peer mode) instead")
        p.add_argument("--prefix", default=None, help="key prefix (default: the --config file's, else lensd)")
    add_config_argument(p, "its [zenoh] section (connect, tls, auth, key_prefix) is used")



def run_command(func, args) -> int:
    """Call ``func(args)``; map what it raises to one line on stderr and an exit code."""
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        print("lensd: interrupted", file=sys.stderr)
        return EX_INTERRUPTED
    except BrokenPipeError:
        from lensd.cli.watch import silence

        silence(sys.stdout)
        return 0
    except LensdError as e:
        traceback_if_debug()
        return fail(describe(e, 2000), e.exit_code)
    except Exception as e:  # noqa: BLE001 - a bug: one line, not a traceback on a user's terminal
        traceback_if_debug()
        return fail(f"internal error: {type(e).__name__}: {describe(e)} "
                     "(a bug in lensd; LENSD_DEBUG=1 shows the traceback)", EX_SOFTWARE)


def traceback_if_debug() -> None:
    if os.environ.get("LENSD_DEBUG") == "1":
        import traceback

        traceback.print_exc()
