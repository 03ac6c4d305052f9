"""Finding a Speck2f devkit: USB by vendor id (pyusb), samna present and real, and the
``auto`` backend choice. ``lensd devices`` prints :func:`report`.

Devkits are matched by the one list in :mod:`lensd.core.usbids` (337d SynSense, any
product; 04b4:00f3, the FX3 boot loader, only), the same the udev rule grants; the config
key ``device.speck.vendor_ids`` defaults to it. The pyusb backend and the samna probe
are handed in, so tests need neither libusb nor samna.
"""
from __future__ import annotations

import errno
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Callable

from lensd.core.usbids import matches, parse_id
from lensd.devices.speck import SamnaStatus, samna_status

if TYPE_CHECKING:
    from lensd.config import Config

UDEV_RULE_PATH = "/etc/udev/rules.d/60-lensd-speck.rules"
UDEV_FIX = (
    f"give the devkit to the plugdev group with lensd's udev rule ({UDEV_RULE_PATH}: SynSense's vendor id\n"
    "  337d and the FX3 boot loader 04b4:00f3 only, MODE 0660): `sudo lensd install` puts it there (or copy\n"
    "  systemd/60-lensd-speck.rules), then `sudo udevadm control --reload && sudo udevadm trigger`, add\n"
    "  your user to plugdev, and replug the devkit"
)
LIBUSB_FIX = "install libusb 1.0 (Debian/Ubuntu/JetPack: sudo apt-get install libusb-1.0-0)"


@dataclass
class UsbDevice:
    bus: int
    address: int
    vendor_id: str
    product_id: str
    product: str | None = None  # the product string, when it can be read
    problem: str | None = None  # why the product string could not be read

    def describe(self) -> str:
        what = self.product or "(product string not readable)"
        s = f"USB {self.bus}:{self.address}  {self.vendor_id}:{self.product_id}  {what}"
        return s + (f"\n    {self.problem}" if self.problem else "")


@dataclass
class Report:
    devices: list[UsbDevice] = field(default_factory=list)
    usb_problem: str | None = None  # libusb missing, or listing failed
    samna: SamnaStatus | None = None
    vendor_ids: tuple[str, ...] = ()
    samna_devkits: list[str] | None = None  # what the real samna lists, when it is real
    samna_problem: str | None = None

    @property
    def permission_problem(self) -> bool:
        return any(d.problem and "permission" in d.problem for d in self.devices)

    def as_dict(self) -> dict[str, Any]:
        return {
            "devices": [asdict(d) for d in self.devices],
            "usb_problem": self.usb_problem,
            "samna": None if self.samna is None else dict(asdict(self.samna), install_command=self.samna.install_command),
            "vendor_ids": list(self.vendor_ids),
            "samna_devkits": self.samna_devkits,
            "samna_problem": self.samna_problem,
            "udev_fix": UDEV_FIX if self.permission_problem else None,
        }

    def describe(self) -> str:
        out = []
        if self.usb_problem:
            out.append(f"USB: {self.usb_problem}")
        elif not self.devices:
            out.append(f"USB: no SynSense devkit (vendor ids {', '.join(self.vendor_ids)}) is plugged in")
        else:
            out.append(f"USB: {len(self.devices)} SynSense device(s):")
            out += ["  " + d.describe().replace("\n", "\n  ") for d in self.devices]
        if self.permission_problem:
            out.append(UDEV_FIX)
        s = self.samna
        if s is not None:
            if s.state == "real":
                out.append(f"samna: {s.detail}")
                if self.samna_problem:
                    out.append(f"  {self.samna_problem}")
                elif self.samna_devkits is not None:
                    out.append("  samna sees: " + (", ".join(self.samna_devkits) or "no Speck2f devkit"))
            elif s.state == "loader":
                out.append(f"samna: {s.detail}\n  install the real one: {s.install_command}")
            else:
                out.append(f"samna: not installed (the speck backend needs it): {s.install_command}")
        return "\n".join(out)


def _hex(v: int) -> str:
    return f"{int(v):04x}"


def list_usb(vendor_ids: tuple[str, ...], backend: Any = None) -> tuple[list[UsbDevice], str | None]:
    """USB devices matching one of ``vendor_ids`` ("337d" any product, "04b4:00f3" that one), and a problem string (libusb missing, or
    listing failed) or None. ``backend`` is a pyusb backend (None: pyusb's default)."""
    try:
        import usb.core
        import usb.util
    except ImportError:
        return [], "pyusb is not installed (pip install pyusb)"
    ids = tuple(p for p in (parse_id(v) for v in vendor_ids) if p is not None)
    try:
        found = list(usb.core.find(find_all=True, backend=backend,
                                   custom_match=lambda d: matches(ids, _hex(d.idVendor), _hex(d.idProduct))))
    except usb.core.NoBackendError:
        return [], f"libusb is missing, so USB cannot be listed: {LIBUSB_FIX}"
    except Exception as e:  # noqa: BLE001 - a USB stack failure is a finding, not a crash
        return [], f"listing USB devices failed: {e}"
    out = []
    for d in sorted(found, key=lambda d: (int(d.bus or 0), int(d.address or 0))):
        dev = UsbDevice(int(d.bus or 0), int(d.address or 0), _hex(d.idVendor), _hex(d.idProduct))
        try:
            dev.product = usb.util.get_string(d, d.iProduct) if d.iProduct else None
        except usb.core.USBError as e:
            if e.errno in (errno.EACCES, errno.EPERM) or "ccess" in str(e):
                dev.problem = f"permission denied reading it (USB {dev.bus}:{dev.address}): see the udev rule below"
            else:
                dev.problem = f"cannot read its strings: {e}"
        except (ValueError, NotImplementedError) as e:  # no language ids: usually no permission
            dev.problem = f"permission denied reading it, or no string descriptors ({e}): see the udev rule below"
        out.append(dev)
    return out, None


def samna_devkits() -> list[str]:
    """The Speck2f devkits the real samna lists ("Speck2fDevKit at USB 4:55"); only called
    once :func:`samna_status` said the installed samna is real."""
    from lensd.devices.speck import import_samna, speck_devkits

    return [f"{i.device_type_name} at USB {int(i.usb_bus_number)}:{int(i.usb_device_address)}"
            for i in speck_devkits(import_samna())]


def report(cfg: "Config", *, usb_backend: Any = None, samna_probe: Callable[[], SamnaStatus] = samna_status,
           samna_lister: Callable[[], list[str]] = samna_devkits) -> Report:
    ids = tuple(cfg.device.speck.vendor_ids)
    devs, problem = list_usb(ids, usb_backend)
    rep = Report(devices=devs, usb_problem=problem, samna=samna_probe(), vendor_ids=ids)
    if rep.samna is not None and rep.samna.state == "real":
        try:
            rep.samna_devkits = list(samna_lister())
        except Exception as e:  # noqa: BLE001 - samna's own failure is a finding
            rep.samna_problem = f"samna cannot list devices: {e}"
    return rep


def choose_auto(cfg: "Config", *, usb_backend: Any = None, samna_probe: Callable[[], SamnaStatus] = samna_status,
                samna_lister: Callable[[], list[str]] = samna_devkits) -> tuple[str, str]:
    """``device.backend = "auto"``: ("speck", why) when a devkit is on USB and a real samna
    is installed, else ("sim", why not). The reason is what the daemon logs. Where pyusb
    cannot list USB (no system libusb) but samna is real, samna's own list decides."""
    rep = report(cfg, usb_backend=usb_backend, samna_probe=samna_probe, samna_lister=samna_lister)
    s = rep.samna
    if rep.usb_problem:
        if rep.samna_devkits:
            return "speck", f"auto: samna lists {rep.samna_devkits[0]} (pyusb could not look: {rep.usb_problem})"
        return "sim", f"auto: no devkit seen ({rep.usb_problem})"
    if not rep.devices:
        return "sim", f"auto: no SynSense devkit on USB (vendor ids {', '.join(rep.vendor_ids)})"
    d = rep.devices[0]
    where = f"devkit {d.vendor_id}:{d.product_id} at USB {d.bus}:{d.address}"
    if s is None or s.state != "real":
        why = "samna is not installed" if s is None or s.state == "missing" else "the installed samna is PyPI's loader"
        return "sim", f"auto: {where}, but {why} ({(s or SamnaStatus('missing', '', '', '')).install_command})"
    return "speck", f"auto: {where} and samna {s.version or '(version unknown)'}"
