"""Bus clients: ``lensd watch`` and ``lensd status``."""
from __future__ import annotations

import signal
import sys

from lensd.cli.common import add_client_arguments, command, int_at_least, number_at_least
from lensd.cli.text import printable
from lensd.errors import EX_UNAVAILABLE, EX_USAGE

# --- watch and status ---------------------------------------------------------------------

def _open_client(args, command: str, err):
    from lensd.bus.session import Bus, BusError
    from lensd.config import DEFAULT_LISTEN, client_zenoh_from_file
    from lensd.daemon.log import configure_logging

    # stdout carries the table or the JSON stream: our own logs go to stderr.
    configure_logging("warning", "auto", stream=sys.stderr)
    try:
        # TLS, user/password and default endpoints from --config (lensd.config.client_zenoh)
        zcfg = client_zenoh_from_file(getattr(args, "config", None), tuple(args.connect or ()),
                                      scout=args.scout, prefix=args.prefix)
        args.prefix = zcfg.key_prefix
        return Bus.open(zcfg, None, args.prefix)
    except BusError as exc:  # a bad --config is a ConfigError: 78, from the one handler
        where = ", ".join(args.connect or ()) or ("multicast scouting" if args.scout else DEFAULT_LISTEN)
        print(printable(f"lensd {command}: cannot reach {where}: {exc}"), file=err)
        return None


def _check_robot(args, command: str, err) -> bool:
    from lensd.config import robot_id_problem

    problem = args.robot != "all" and robot_id_problem(args.robot)
    if problem:
        print(printable(f"lensd {command}: robot id {args.robot!r} {problem}"), file=err)
    return not problem


class _Terminated(Exception):
    """SIGTERM while watching: unwind (restoring the terminal) and exit 0."""


def cmd_watch(args, out=None, err=None) -> int:
    """``lensd watch``: 0 when stopped (Ctrl-C, SIGTERM, --count, --duration), 69 when the
    bus cannot be reached, 2 for a bad robot id."""
    import queue

    from lensd.bus import protocol
    from lensd.cli import watch
    from lensd.config import DEFAULT_LISTEN

    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    if not _check_robot(args, "watch", err):
        return EX_USAGE
    bus = _open_client(args, "watch", err)
    if bus is None:
        return EX_UNAVAILABLE
    events: queue.Queue = queue.Queue()
    sel = "*" if args.robot == "all" else args.robot
    prefix = args.prefix
    screen = watch.Screen(out, tty=False if args.json else None)
    old_term = None

    def on_term(*_):
        raise _Terminated()

    try:
        old_term = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread (tests): Ctrl-C/SIGTERM are the caller's
        pass
    try:
        bus.subscribe(f"{prefix}/{sel}/**", lambda r: events.put(("sample", r)))
        bus.subscribe_liveliness(f"{prefix}/{sel}/{protocol.KEY_ALIVE}", lambda k, a: events.put(("alive", k, a)))
        for reply in bus.get(f"{prefix}/{sel}/*", timeout=2.0):
            if reply.ok and reply.key:
                events.put(("reply", reply))
        where = ", ".join(args.connect or ()) or ("scouting" if args.scout else DEFAULT_LISTEN)
        watch.watch_loop(events, watch.WatchState(prefix=prefix), as_json=args.json, count=args.count,
                         duration=args.duration, title=f"lensd watch {args.robot} ({where})", out=out, err=err,
                         screen=screen)
        return 0
    except (KeyboardInterrupt, _Terminated):
        return 0
    except BrokenPipeError:  # lensd watch --json | head
        watch.silence(out)
        return 0
    finally:
        screen.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        bus.close()


def cmd_status(args, out=None, err=None) -> int:
    """``lensd status``: 0 with at least one status, 69 with none in time (the daemon not
    reachable: the one rule of every client, see lensd.errors)."""
    from lensd.bus import protocol
    from lensd.cli import watch

    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    if not _check_robot(args, "status", err):
        return EX_USAGE
    bus = _open_client(args, "status", err)
    if bus is None:
        return EX_UNAVAILABLE
    try:
        sel = "*" if args.robot == "all" else args.robot
        replies = bus.get(f"{args.prefix}/{sel}/{protocol.KEY_STATUS}", timeout=args.timeout)
    finally:
        bus.close()
    found = watch.statuses(replies, err)
    if not found:
        print(f"lensd status: no status from {args.robot} within {args.timeout:g} s", file=err)
        return EX_UNAVAILABLE
    try:
        for i, (key, msg) in enumerate(found):
            if args.json:
                print(watch.json_line(key, msg), file=out)
            else:
                if i:
                    print(file=out)
                print("\n".join(watch.render_status(msg)), file=out)
        out.flush()
    except BrokenPipeError:
        watch.silence(out)
    return 0



def add_arguments(sub) -> None:
    w = command(sub, "watch", "show the place estimates of one robot or all, live",
                "Live table of each robot's place, score, margin, pose, power and map, redrawn once a second "
                "(on a terminal in the alternate screen, restored on exit); --json streams every message as one "
                "JSON line instead (lensd's 'gpspipe -w').")
    w.add_argument("robot", nargs="?", default="all", help="robot id, or 'all' (default)")
    add_client_arguments(w)
    w.add_argument("--json", action="store_true", help="one JSON line per message instead of the table")
    w.add_argument("--count", type=int_at_least(1), metavar="N",
                   help="stop after N messages (with --json: N lines, liveliness lines included; default: never)")
    w.add_argument("--duration", type=number_at_least(0, strict=True), metavar="S",
                   help="stop after S seconds (default: never)")
    w.set_defaults(func=cmd_watch)

    s = command(sub, "status", "ask a robot for its status once (exit 69 if no reply)",
                "Query <prefix>/<robot>/status and print it; exit 69 when no robot answers in time, so it doubles "
                "as a health check in scripts.")
    s.add_argument("robot", help="robot id, or 'all'")
    add_client_arguments(s)
    s.add_argument("--json", action="store_true", help="print the status message as JSON")
    s.add_argument("--timeout", type=number_at_least(0, strict=True), default=3.0, metavar="S",
                   help="seconds to wait for replies")
    s.set_defaults(func=cmd_status)

