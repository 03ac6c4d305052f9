"""The one list of USB ids that mean "a Speck2f devkit": what ``lensd devices`` and
``device.backend = auto`` look for, what the udev rule (systemd/60-lensd-speck.rules)
grants to plugdev, and what ``lensd install`` asks ``udevadm trigger`` to re-apply.

SynSense publishes no product table (337d:5bc9 is one unverified report of a Speck2f
devkit), so SynSense's own vendor id matches every product. Cypress (04b4) is matched
only as 04b4:00f3, the boot loader of the FX3 USB controller these devkits are built on:
every other Cypress device (keyboards, USB-serial bridges) is somebody else's. Vendor
152a, which discovery once listed, is not SynSense's, and no devkit was ever seen with it.
"""
from __future__ import annotations

import re

DEVKIT_USB_IDS: tuple[tuple[str, str | None], ...] = (("337d", None), ("04b4", "00f3"))
"""(vendor id, product id or None for any product), lower-case 4-digit hex."""

_ID_RE = re.compile(r"^(?P<v>[0-9a-fA-F]{4})(?::(?P<p>[0-9a-fA-F]{4}))?$")


def id_text(pair: tuple[str, str | None]) -> str:
    """``"337d"`` or ``"04b4:00f3"``: how the config key ``device.speck.vendor_ids`` writes a pair."""
    return pair[0] if pair[1] is None else f"{pair[0]}:{pair[1]}"


DEFAULT_ID_TEXTS: tuple[str, ...] = tuple(id_text(p) for p in DEVKIT_USB_IDS)


def parse_id(text: str) -> tuple[str, str | None] | None:
    """``"337d"`` -> ("337d", None), ``"04b4:00f3"`` -> ("04b4", "00f3"); None if malformed."""
    m = _ID_RE.match(text)
    if not m:
        return None
    return m["v"].lower(), (m["p"].lower() if m["p"] else None)


def matches(ids: tuple[tuple[str, str | None], ...], vendor: str, product: str) -> bool:
    """Whether USB ``vendor:product`` (hex) is one of ``ids``."""
    vendor, product = vendor.lower(), product.lower()
    return any(v == vendor and (p is None or p == product) for v, p in ids)


def udevadm_triggers(ids: tuple[tuple[str, str | None], ...] = DEVKIT_USB_IDS) -> list[list[str]]:
    """One ``udevadm trigger`` per pair (its --attr-match options are ANDed): the devices
    the rule covers that are already plugged in get the rule without a replug."""
    out = []
    for v, p in ids:
        argv = ["udevadm", "trigger", "--subsystem-match=usb", f"--attr-match=idVendor={v}"]
        if p is not None:
            argv.append(f"--attr-match=idProduct={p}")
        out.append(argv)
    return out


def udev_rule_ids(text: str) -> set[tuple[str, str | None]]:
    """The (vendor, product) pairs a udev rules file grants (its ``ATTR{idVendor}==`` lines)."""
    found = set()
    for line in text.splitlines():
        if line.lstrip().startswith("#"):
            continue
        v = re.search(r'ATTR\{idVendor\}=="([0-9a-fA-F]{4})"', line)
        if v:
            p = re.search(r'ATTR\{idProduct\}=="([0-9a-fA-F]{4})"', line)
            found.add((v[1].lower(), p[1].lower() if p else None))
    return found
