"""The host's own power rails: the INA3221 monitors of an NVIDIA Jetson, from sysfs.

The paper compares the chip's 2.7 mW with the Jetson's ~4.6 W; this puts the Jetson's side
on the same bus, as a ``lensd.power/1`` body with ``source: "host"`` (its own key,
``<prefix>/<robot>/power/host``), one track per rail, named as the board labels it.

Two sysfs layouts, both read here (``root`` is ``/sys``; tests hand in a fake tree):

``iio`` — Jetson Nano, TX1, TX2, Xavier (L4T 32.x), driver ``ina3221x``:
    ``bus/i2c/drivers/ina3221x/<dev>/iio:device<N>/rail_name_<i>`` (e.g. ``POM_5V_IN``)
    with ``in_power<i>_input`` in **mW** (and ``in_current<i>_input`` mA,
    ``in_voltage<i>_input`` mV, not needed).

``hwmon`` — Orin and later (L4T 34+, JetPack 5/6), the mainline ``ina3221`` driver:
    ``bus/i2c/drivers/ina3221/<dev>/hwmon/hwmon<N>/in<i>_label`` (e.g. ``VDD_IN``) with
    ``in<i>_input`` (bus voltage, **mV**) and ``curr<i>_input`` (**mA**); power is their
    product. Channels without a current (the driver's shunt-sum ``in4..in7``) are not rails.
    Any ``class/hwmon/hwmon<N>`` whose ``name`` is ``ina3221`` is read the same way.

Nothing here has run on a Jetson: the layouts are those of NVIDIA's L4T documentation and
the kernel drivers' ABI; the tests use fake trees of each (``tests/test_hostpower.py``).
A machine without these files has no host power: :func:`open_host_power` returns None and
the reason (the daemon logs it once), never an error. A rail that cannot be read is left
out of that reading and counted.
"""
from __future__ import annotations

import glob
import os
from dataclasses import dataclass, field
from pathlib import Path

from lensd.devices.base import PowerReading

SOURCE = "host"


@dataclass(frozen=True)
class Rail:
    """One rail: ``name`` as the board labels it, ``layout`` ``iio`` or ``hwmon``, and its
    files (``power`` mW for iio; ``voltage`` mV and ``current`` mA for hwmon)."""

    name: str
    layout: str
    power: str | None = None
    voltage: str | None = None
    current: str | None = None


def _read_text(path: str) -> str:
    with open(path, encoding="ascii", errors="replace") as f:
        return f.read().strip()


def _read_number(path: str) -> float:
    return float(_read_text(path))


def _iio_rails(root: str) -> list[Rail]:
    rails = []
    for d in sorted(glob.glob(os.path.join(root, "bus/i2c/drivers/ina3221x/*/iio:device*"))):
        for name_file in sorted(glob.glob(os.path.join(d, "rail_name_*"))):
            i = name_file.rsplit("_", 1)[1]
            power = os.path.join(d, f"in_power{i}_input")
            if not i.isdigit() or not os.path.isfile(power):
                continue
            try:
                name = _read_text(name_file)
            except OSError:
                continue
            rails.append(Rail(name or f"rail{i}", "iio", power=power))
    return rails


def _hwmon_dirs(root: str) -> list[str]:
    dirs = set(glob.glob(os.path.join(root, "bus/i2c/drivers/ina3221/*/hwmon/hwmon*")))
    for d in glob.glob(os.path.join(root, "class/hwmon/hwmon*")):
        try:
            if _read_text(os.path.join(d, "name")) == "ina3221":
                dirs.add(d)
        except OSError:
            continue
    real: dict[str, str] = {}
    for d in sorted(dirs):  # the same device under both paths once
        real.setdefault(os.path.realpath(d), d)
    return sorted(real.values())


def _hwmon_rails(root: str) -> list[Rail]:
    rails = []
    for d in _hwmon_dirs(root):
        for curr in sorted(glob.glob(os.path.join(d, "curr*_input"))):
            i = os.path.basename(curr)[4:-6]
            volt = os.path.join(d, f"in{i}_input")
            if not i.isdigit() or not os.path.isfile(volt):
                continue
            label = os.path.join(d, f"in{i}_label")
            try:
                name = _read_text(label) if os.path.isfile(label) else f"in{i}"
            except OSError:
                name = f"in{i}"
            rails.append(Rail(name, "hwmon", voltage=volt, current=curr))
    return rails


def find_rails(root: str | os.PathLike[str] = "/sys") -> list[Rail]:
    """Every INA3221 rail under ``root``, iio layout first; a name seen twice gets ``_2``, ..."""
    rails = _iio_rails(str(root)) + _hwmon_rails(str(root))
    seen: dict[str, int] = {}
    out = []
    for r in rails:
        n = seen.get(r.name, 0) + 1
        seen[r.name] = n
        out.append(r if n == 1 else Rail(f"{r.name}_{n}", r.layout, r.power, r.voltage, r.current))
    return out


@dataclass
class HostPower:
    """Reads the rails; :meth:`read` gives a :class:`PowerReading` in watts, ``source`` host."""

    rails: list[Rail]
    failures: dict[str, int] = field(default_factory=dict)

    def read_rail(self, r: Rail) -> float:
        if r.layout == "iio":
            return _read_number(r.power) / 1e3  # mW
        return _read_number(r.voltage) * _read_number(r.current) / 1e6  # mV x mA

    def read(self) -> PowerReading | None:
        """This instant's power of every rail that reads (watts; a failing rail is left out and
        counted in :attr:`failures`); None when none reads."""
        tracks = {}
        for r in self.rails:
            try:
                w = self.read_rail(r)
            except (OSError, ValueError):
                self.failures[r.name] = self.failures.get(r.name, 0) + 1
                continue
            tracks[r.name] = w
        return PowerReading(tracks, SOURCE) if tracks else None

    def describe(self) -> dict:
        layouts = sorted({r.layout for r in self.rails})
        return {"rails": [r.name for r in self.rails], "layout": "+".join(layouts), "failures": dict(self.failures)}


def open_host_power(root: str | os.PathLike[str] = "/sys") -> tuple[HostPower | None, str]:
    """(the reader, what was found) or (None, why not): no INA3221 rails under ``root`` is
    the usual case off a Jetson, a reason for one log line, not an error."""
    rails = find_rails(root)
    if not rails:
        return None, (f"no INA3221 power rails under {Path(root)} (ina3221x iio or ina3221 hwmon): "
                      "not a Jetson, or its power monitor driver is not loaded")
    hp = HostPower(rails)
    return hp, f"{len(rails)} rail(s) ({hp.describe()['layout']}): {', '.join(r.name for r in rails)}"
