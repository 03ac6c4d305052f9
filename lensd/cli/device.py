"""The Speck2f devkit: ``lensd map chip-config``, ``lensd devices``, ``lensd chip-check``."""
from __future__ import annotations

import json

from lensd.cli.common import add_config_argument, command, fail
from lensd.errors import LensdError

# --- the Speck2f devkit: chip-config, devices, chip-check -------------------------------------

def cmd_chip_config(a) -> int:
    """``lensd map chip-config MAP [--json]``: the Speck2f configuration a map becomes."""
    from lensd.devices import speck_config
    from lensd.io import mapfile

    m = mapfile.load(a.map)
    try:
        desc = speck_config.build_config(m, pass_sensor_events=not a.replay)
    except speck_config.ChipConfigError as e:
        return fail(f"map {m.map_id} cannot go on Speck2f: {e}", 1)
    desc["lensd"]["map_id"] = m.map_id
    if a.json:
        print(speck_config.to_json(desc, indent=None if a.compact else 1))
    else:
        print(f"map {m.map_id}: {m.shape[0]}-{m.shape[1]}-{m.shape[2]} on Speck2f")
        print(speck_config.summary(desc))
    return 0


def cmd_devices(a) -> int:
    """``lensd devices``: SynSense devkits on USB, and whether samna can drive them."""
    from lensd.config import load_config
    from lensd.devices import discovery

    cfg = load_config(a.config) if a.config else load_config(None)
    rep = discovery.report(cfg)
    if a.json:
        print(json.dumps(rep.as_dict(), indent=1))
    else:
        print(rep.describe())
    return 0 if rep.devices else 1


def cmd_chip_check(a) -> int:
    """``lensd chip-check --map MAP --events FILE``: the chip against the software Speck."""
    from lensd.config import load_config
    from lensd.devices import chip_check
    from lensd.io import mapfile
    from lensd.io.eventfiles import read_events

    cfg = load_config(a.config) if a.config else load_config(None)
    m = mapfile.load(a.map)
    ev = read_events(a.events)

    try:
        rep = chip_check.run(cfg, m, ev, seconds=a.seconds)
    except LensdError as e:  # no devkit, no samna, or it went away: say so (69)
        return fail(str(e), e.exit_code)
    print(json.dumps(rep, indent=1) if a.json else chip_check.describe(rep))
    return 0 if rep["winner_agreement"] >= a.min_agreement else 1


def add_arguments(sub, map_sub) -> None:
    x = command(map_sub, "chip-config", "print the Speck2f configuration a map becomes (samna's field names)",
                "Print what lensd sends to a Speck2f for MAP: dvs_layer, dvs_filter and cnn_layers (one per core, "
                "with core, dimensions, weights [out][in][x][y], thresholds, destinations, monitor_enable), in "
                "samna's field names. Pure: no devkit or samna needed. Exit 1 when the map cannot go on the chip.")
    x.add_argument("map", metavar="MAP", help="a .lensmap file")
    x.add_argument("--json", action="store_true", help="the whole configuration, weights included, as JSON")
    x.add_argument("--compact", action="store_true", help="with --json: on one line")
    x.add_argument("--replay", action="store_true",
                   help="as chip-check configures it: pass_sensor_events false (recorded events are written in)")
    x.set_defaults(func=cmd_chip_config)
    d = command(sub, "devices", "list SynSense devkits on USB and whether samna can drive them",
                "List USB devices with a SynSense vendor id (device.speck.vendor_ids: bus, address, ids, product "
                "string), say whether samna is installed and real (not PyPI's loader), and what to do when libusb "
                "is missing or permissions stop lensd reading the devkit. Exit 1 when no devkit is found.")
    add_config_argument(d, "its device.speck.vendor_ids are used")
    d.add_argument("--json", action="store_true", help="the findings as one JSON object")
    d.set_defaults(func=cmd_devices)
    c = command(sub, "chip-check", "run recorded events through the devkit and the software Speck; compare",
                "Feed a recording into a Speck2f devkit (through samna's input node, pass_sensor_events false) "
                "and through the software Speck, on the same map; report per-bin agreement of the place spike "
                "counts and of the winning place, and samna's warnings. Exit 69 without a devkit (or samna), "
                "1 when the winning place agrees in fewer bins than --min-agreement.")
    c.add_argument("--map", required=True, metavar="MAP", help="a .lensmap file")
    c.add_argument("--events", required=True, metavar="FILE", help="recorded sensor events (.npz, .npy, .csv, .aedat4)")
    add_config_argument(c, "its device.speck section (which devkit, latency) is used")
    c.add_argument("--seconds", type=float, default=None, metavar="S", help="only the first S seconds of the recording")
    c.add_argument("--min-agreement", type=float, default=0.9, metavar="FRACTION",
                   help="exit 1 when the winning place agrees in fewer bins than this (default 0.9)")
    c.add_argument("--json", action="store_true", help="the report as one JSON object")
    c.set_defaults(func=cmd_chip_check)


