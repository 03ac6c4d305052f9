"""``lensd run`` (the daemon) and ``lensd map push`` (its admin client)."""
from __future__ import annotations

import argparse
import os
import signal
import time
from pathlib import Path

from lensd.cli.common import (
    Progress,
    add_client_arguments,
    add_config_argument,
    add_connect_argument,
    command,
    fail,
    number_at_least,
    unavailable,
)
from lensd.cli.text import printable
from lensd.errors import UsageError

# --- run and map push (the daemon and its admin client) ---------------------------------------

#: command-line option -> configuration key (None values: option not given)
_RUN_OVERRIDES = {
    "robot_id": "robot_id", "map": "map.file", "map_dir": "map.dir", "device": "device.backend",
    "listen": "zenoh.listen", "connect": "zenoh.connect", "speed": "device.sim.speed",
    "source": "device.sim.source", "source_path": "device.sim.path",
}
#: flags that set a configuration key to a fixed value when given
_RUN_FLAGS = {"no_scouting": ("zenoh.scouting", False), "allow_remote_load": ("map.allow_remote_load", True),
              "allow_teach": ("map.allow_teach", True),
              "loop": ("device.sim.loop", True)}


def _run_overrides(a) -> dict:
    """The named options and every ``--set KEY=VALUE``, as dotted configuration keys. A
    key given both ways is refused (which one was meant?)."""
    from lensd.config import parse_override

    o: dict = {}
    for opt, key in _RUN_OVERRIDES.items():
        v = getattr(a, opt)
        if v is not None and v != []:
            o[key] = list(v) if isinstance(v, list) else v
    for opt, (key, value) in _RUN_FLAGS.items():
        if getattr(a, opt):
            o[key] = value
    option_of = {key: "--" + opt.replace("_", "-") for opt, key in _RUN_OVERRIDES.items()}
    option_of.update({key: "--" + opt.replace("_", "-") for opt, (key, _) in _RUN_FLAGS.items()})
    named = set(o)
    for text in a.set or ():
        key, value = parse_override(text)
        if key in named:
            raise UsageError(f"--set {key}=... and {option_of[key]} both set {key}: give one")
        o[key] = value
    return o


def _config_path(a) -> str | None:
    """``--config``, else ``$LENSD_CONFIG`` (it must exist), else /etc/lensd/lensd.toml if
    it exists, else none (every key has a default)."""
    from lensd.config import default_config_path

    if a.config:
        return a.config
    p = default_config_path()
    return None if p is None else str(p)


def _demo_factory(progress: Progress, stop=None):
    """The daemon's device factory, building the demo route where it will be needed and is
    not cached yet, with a log line saying so and a progress bar on a terminal (the daemon
    is on the bus, state ``starting``, meanwhile). Where only the demo map is needed, the
    device is opened once first, so a bad ``--source-path`` is said before the build."""
    from lensd.devices import choose_backend, open_device

    def build(cfg) -> None:
        import structlog

        from lensd.maps import demo

        if demo.is_cached(seed=cfg.device.sim.seed):
            return
        log = structlog.get_logger("lensd.demo")
        log.info("building the demo route: first start only, then cached", seconds=demo.DEMO_SECONDS,
                 cache=str(demo.cache_dir()))
        t0 = time.monotonic()

        from lensd.daemon.service import StartCancelled

        def step(done, total, what):  # every rendered block / epoch: a stop asked for ends the build here
            if stop is not None and stop.is_set():
                raise StartCancelled("stopped during the demo build (nothing cached; it is built at the next start)")
            progress(done, total, what)

        try:
            demo.demo_assets(seed=cfg.device.sim.seed, progress=step)
        finally:
            progress.done()
        log.info("demo route ready", build_s=round(time.monotonic() - t0, 1))

    def demo_map_needed(cfg) -> bool:
        d = Path(cfg.map.dir)
        return (not cfg.map.file and cfg.map.demo_if_empty
                and not (d.is_dir() and any(p.suffix == ".lensmap" for p in d.iterdir())))

    def factory(cfg):
        from lensd.maps import demo

        sim = choose_backend(cfg)[0] == "sim"
        if sim and not demo.is_cached(seed=cfg.device.sim.seed):
            if cfg.device.sim.source == "synthetic":
                build(cfg)
            elif demo_map_needed(cfg):
                open_device(cfg).close()  # a bad source is said now, not after the build
                build(cfg)  # (and the device's replay clock starts after it, below)
        return open_device(cfg)

    return factory


def controlling_tty_fd() -> int | None:
    """The first of stdin, stdout, stderr that is a terminal (a foreground ``lensd run``),
    or None (systemd, a pipe): what :func:`terminal_hung_up` watches."""
    for fd in (0, 1, 2):
        try:
            if os.isatty(fd):
                return fd
        except OSError:
            continue
    return None


def terminal_hung_up(fd: int | None) -> bool:
    """Whether the terminal on ``fd`` is gone: after a hangup (the window closed, ssh
    dropped) the kernel answers its file descriptors' terminal ioctls with EIO, so
    ``isatty`` turns false; for ``kill -HUP`` the terminal is still there."""
    if fd is None:
        return False
    try:
        return not os.isatty(fd)
    except OSError:
        return True


def cmd_run(a) -> int:
    from lensd.config import load_config
    from lensd.daemon.log import configure_logging
    from lensd.daemon.service import Daemon

    overrides = _run_overrides(a)
    path = _config_path(a)
    cfg = load_config(path, overrides)  # ConfigError -> 78 in main()
    configure_logging(cfg.log.level, cfg.log.format)
    d = Daemon(cfg, path, overrides)
    d.device_factory = _demo_factory(Progress(), d.stop_requested)
    import structlog

    tty = controlling_tty_fd()
    log = structlog.get_logger("lensd.daemon")

    def on_stop(signum, _frame):
        if not d.stop_requested.is_set() and d.state == "starting":  # said at once, not after the build
            log.info("stopping: asked during the start; the demo build stops at its next step",
                     signal=signal.Signals(signum).name)
        d.stop_requested.set()

    def on_hup(_signum, _frame):
        if terminal_hung_up(tty):  # the terminal closed: a foreground daemon goes with it (frees its port)
            log.info("the controlling terminal hung up: stopping")
            d.stop_requested.set()
        else:  # kill -HUP / systemctl reload
            d.reload_requested.set()

    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGHUP, on_hup)
    return d.run()


def cmd_push(a) -> int:
    """``lensd map push MAP ROBOT_ID``: send a map to a daemon's map/load queryable."""
    from lensd.bus import protocol
    from lensd.bus.session import Bus
    from lensd.errors import EX_FAILURE
    from lensd.io import mapfile as mf

    try:
        data = Path(a.file).read_bytes()
    except OSError as e:
        raise mf.MapError(f"{a.file}: {e.strerror or e}") from None
    try:
        from lensd.io import atlas as atlasfile

        # refuse locally what the daemon would refuse (an atlas: every segment)
        atlasfile.loads(data) if atlasfile.is_atlas(data) else mf.loads(data)
    except mf.MapError as e:
        raise mf.MapError(f"{a.file}: {e}") from None
    from lensd.config import client_zenoh_from_file

    # the daemon's default endpoint, no scouting; TLS and user/password from --config
    zc = client_zenoh_from_file(getattr(a, "config", None), tuple(a.connect or ()))
    where = ", ".join(zc.connect)
    with Bus.open(zc) as bus:
        replies = bus.get(protocol.key(zc.key_prefix, a.robot_id, protocol.KEY_MAP_LOAD), payload=data, timeout=a.timeout)
        if not replies:  # off there, or nothing there: the status says which (69 either way)
            return unavailable(bus, zc.key_prefix, a.robot_id, "remote_load", where)
    r = replies[0]
    if not r.ok:
        return fail(f"{a.robot_id} refused: {r.error_reason()}", EX_FAILURE)
    msg = r.decode(protocol.SCHEMA_MAP)
    what = f"map {msg['map_id']}" if msg.get("map_id") else a.file
    print(printable(f"{a.robot_id}: {what} {msg.get('event')}" + (f": {msg.get('reason')}" if msg.get("reason") else "")))
    return 0 if msg.get("event") == "loaded" else EX_FAILURE


def _existing_dir(text: str) -> str:
    p = Path(text)
    if not p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} " + ("is not a directory" if p.exists() else "does not exist"))
    return text


def _override(text: str) -> str:
    from lensd.config import ConfigError, parse_override

    try:
        parse_override(text)
    except ConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def add_arguments(sub, map_sub) -> None:
    from lensd.config import Config

    c = Config()
    r = command(sub, "run", "run the daemon (software Speck on the demo route by default)",
                "Run the place recognition daemon: open the device (a Speck2f, or the software Speck), load a map, "
                "localise once per bin and publish place, power and status on zenoh. With no configuration at all "
                "it builds a synthetic demo route on first start (cached) and localises on it.\n\n"
                "Configuration: --config FILE, else $LENSD_CONFIG, else /etc/lensd/lensd.toml if it exists; "
                "every key has a default (config/lensd.toml documents them). The options below and --set "
                "override single keys and are checked exactly like the file. SIGHUP reloads, SIGTERM/Ctrl-C "
                "finish the current bin and exit 0.")
    add_config_argument(r, "the daemon's configuration (default: $LENSD_CONFIG, else /etc/lensd/lensd.toml "
                           "if present, else none: every key has a default)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", type=_override,
                   help="set any configuration key, repeatable; VALUE is TOML (10, true, \"text\", [\"a\", \"b\"]) "
                        "or a bare string: --set matcher.top_k=3 --set robot_id=r7")
    r.add_argument("--robot-id", metavar="ID", help="this robot's name on the bus (robot_id; default: the hostname)")
    r.add_argument("--map", metavar="MAP", help="a .lensmap to load first (map.file)")
    r.add_argument("--map-dir", metavar="DIR", type=_existing_dir,
                   help=f"an existing directory of maps, watched for new ones (map.dir; default: {c.map.dir})")
    r.add_argument("--device", choices=("auto", "sim", "speck"),
                   help=f"auto: a Speck2f if one is plugged in, else the software Speck (device.backend; "
                        f"default: {c.device.backend})")
    r.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"zenoh endpoint to listen on, repeatable (zenoh.listen; default: {', '.join(c.zenoh.listen)})")
    add_connect_argument(r, "zenoh endpoint (a router, a peer) to connect to, repeatable (zenoh.connect; default: none)")
    r.add_argument("--no-scouting", action="store_true",
                   help="multicast scouting off even where the configuration file turns it on "
                        f"(zenoh.scouting; default: {'on' if c.zenoh.scouting else 'off'})")
    r.add_argument("--speed", type=number_at_least(0, strict=True), metavar="TIMES",
                   help=f"sim: replay speed, times real time (device.sim.speed; default: {c.device.sim.speed:g})")
    r.add_argument("--source", choices=("synthetic", "events", "frames"),
                   help=f"sim: what the software Speck replays (device.sim.source; default: {c.device.sim.source})")
    r.add_argument("--source-path", metavar="PATH",
                   help="sim: the event file (.npy, .npz, .csv, .aedat4) or frame directory for --source "
                        "events/frames (device.sim.path)")
    r.add_argument("--loop", action="store_true",
                   help="sim: replay the event source forever (device.sim.loop); without it the daemon stops, "
                        "exit 0, at the end of the recording")
    r.add_argument("--allow-remote-load", action="store_true",
                   help="serve map/load, so 'lensd map push' can swap maps (map.allow_remote_load)")
    r.add_argument("--allow-teach", action="store_true",
                   help="serve map/teach, so 'lensd teach' can record a route and build its map (map.allow_teach)")
    r.set_defaults(func=cmd_run)
    p = command(map_sub, "push", "send a map to a running daemon (needs map.allow_remote_load)",
                "Send a .lensmap to ROBOT_ID's map/load queryable and wait for the daemon's answer: exit 0 when "
                "it loaded the map, 1 when it refused it (the reason is printed), 69 when no daemon answered.")
    p.add_argument("file", metavar="MAP", help="the .lensmap to send")
    p.add_argument("robot_id", metavar="ROBOT_ID", help="the daemon's robot id (lensd watch shows it)")
    add_client_arguments(p, scout=False)
    p.add_argument("--timeout", type=number_at_least(0, strict=True), default=10.0, metavar="S",
                   help="seconds to wait for the daemon's answer")
    p.set_defaults(func=cmd_push)


