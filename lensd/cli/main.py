"""The ``lensd`` command line: the parser, assembled from one module per group of commands.

Every command runs through :func:`lensd.cli.common.run_command`, the one handler that turns a
:class:`lensd.errors.LensdError` into one line on stderr and the error's exit code, and any
other exception (a bug) into one line and exit 70; ``LENSD_DEBUG=1`` adds the traceback.
Option values are checked when they are parsed (argparse ``type=``), so a bad one is refused
with exit 2 before any work starts.
"""
from __future__ import annotations

import argparse
import sys

from lensd.cli import clients, device, evaluate, install, maps, ros_echo, run, teach
from lensd.cli.common import Parser, run_command
from lensd.errors import EX_USAGE


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="lensd", description=(
        "Visual place recognition with LENS on a SynSense Speck2f: train and check place maps, "
        "run the daemon (on the chip or a software Speck), watch robots on the zenoh bus.\n\n"
        "Start with 'lensd run' (a demo route on the software Speck) and, in a second terminal, "
        "'lensd watch'. 'lensd COMMAND --help' describes each command."))
    p.add_argument("--version", action="version", version=f"lensd {__import__('lensd').__version__}")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND", title="commands")

    ms = maps.add_arguments(sub)
    evaluate.add_arguments(sub)
    run.add_arguments(sub, ms)
    ros_echo.add_arguments(sub)
    install.add_arguments(sub)
    teach.add_arguments(sub, ms)
    clients.add_arguments(sub)
    device.add_arguments(sub, ms)
    return p


def main(argv=None) -> int:
    """Run one command; every failure is one line on stderr and an exit code (see --help)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, or a bad option (already said, one line)
        return e.code if isinstance(e.code, int) else EX_USAGE
    if getattr(args, "func", None) is None:
        parser.print_help()
        return EX_USAGE
    return run_command(args.func, args)

if __name__ == "__main__":
    sys.exit(main())
