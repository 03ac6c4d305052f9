"""The speck backend against a stand-in with samna's shape (tests/samna_standin.py), handed
in; discovery against a stand-in pyusb backend; chip-check's comparison; samna detection."""
from __future__ import annotations

import dataclasses
import errno
import itertools
import types

import numpy as np
import pytest
from helpers import Collector, free_port, places, sensor_events, synthetic_map
from samna_standin import StandinSamna

from lensd.config import load_config
from lensd.devices import DeviceLostError, DeviceMapError, chip_check, discovery
from lensd.devices.sim import SimDevice, source_from_events
from lensd.devices.speck import SamnaStatus, SpeckDevice, import_samna, samna_status
from lensd.errors import MissingPackageError


class FakeClock:
    """Host time that moves only when told (or when the code under test sleeps)."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += max(s, 1e-3)


def cfg(**over):
    base = {"device.speck.presence_poll_s": 0.5}
    base.update(over)
    return load_config(None, base)


def open_on(standin, clock, **kw):
    return SpeckDevice.open(cfg(), samna=standin, clock=clock, sleep=clock.sleep, **kw)


def soft_spikes(m, ev, upto_us):
    src = source_from_events(ev, loop=False)
    ticks = itertools.count(0.0, src.duration_us / 1e6)
    sim = SimDevice(src, clock=lambda: next(ticks), max_read_us=src.duration_us)  # all of it in one read
    sim.load_map(m)
    s, _ = sim.read(0.0)
    return s[s["t"] < upto_us]


# --- the device -----------------------------------------------------------------------------

def test_places_and_power_from_the_standin():
    clock = FakeClock()
    ev = sensor_events(seconds=4)
    sam = StandinSamna(sensor=ev, clock=clock)
    m = synthetic_map()
    dev = open_on(sam, clock)
    dev.load_map(m)
    applied = sam.handle.model.config
    assert applied["cnn_layers"][2]["monitor_enable"] and not applied["cnn_layers"][1]["monitor_enable"]
    assert applied["dvs_layer"]["pass_sensor_events"] is True and sam.sw_running
    got, wm = [], 0
    for _ in range(30):  # 3 s of device time in 100 ms reads
        clock.t += 0.1
        s, wm = dev.read(0.0)
        got.append(s)
    spikes = np.concatenate(got)
    assert wm == 3_000_000 - 100_000  # the stop watch as the host sees it, latency_ms behind
    want = soft_spikes(m, ev, upto_us=int(spikes["t"].max()) + 1)
    assert len(want) > 20 and np.array_equal(spikes, want)
    p = dev.power()
    assert p.source == "speck"
    assert p.tracks == pytest.approx({"io": 1e-4, "ram": 2e-4, "logic": 3e-4, "vddd": 4e-4, "vdda": 5e-4})
    assert dev.power() is None  # nothing new since: no invented reading
    assert dev.stats()["output_spikes"] == len(spikes)
    dev.close()
    assert not sam.opened


def test_power_is_averaged_per_channel_over_the_period():
    clock = FakeClock()
    sam = StandinSamna(clock=clock)
    dev = open_on(sam, clock)
    dev.load_map(synthetic_map())
    sam.power_w = [1.0, 0, 0, 0, 0]
    clock.t += 1.0
    dev.read(0.0)
    sam.power_w = [3.0, 0, 0, 0, 0]
    clock.t += 1.0
    dev.read(0.0)  # 20 samples at 1 W, then 20 at 3 W, in bursts: the mean is 2 W
    assert dev.power().tracks["io"] == pytest.approx(2.0)


def test_a_map_samna_rejects_leaves_the_old_one_running():
    clock = FakeClock()
    sam = StandinSamna(sensor=sensor_events(), clock=clock)
    dev = open_on(sam, clock)
    dev.load_map(synthetic_map())
    before = sam.handle.model.config
    sam.rejects = "cnn_layers[1]: kernel memory exceeded"
    with pytest.raises(DeviceMapError, match="kernel memory exceeded"):
        dev.load_map(synthetic_map(features=8))
    assert sam.handle.model.config is before
    clock.t += 1
    dev.read(0.0)  # still running
    sam.rejects = None
    dev.load_map(synthetic_map(features=8))  # a swap re-applies; states from zero
    assert sam.handle.model.config is not before and sam.handle.model.applied == 2
    with pytest.raises(DeviceMapError, match="per-neuron thresholds"):
        bad = synthetic_map()
        bad.chip.thr_out[0] += 1
        dev.load_map(bad)


def test_unplug_and_samna_errors_are_device_lost_and_it_reopens():
    clock = FakeClock()
    sam = StandinSamna(sensor=sensor_events(), clock=clock)
    dev = open_on(sam, clock)
    dev.load_map(synthetic_map())
    sam.fail_next("get_events", "LIBUSB_ERROR_IO")
    with pytest.raises(DeviceLostError, match="LIBUSB_ERROR_IO"):
        dev.read(0.0)
    dev.close()
    dev = open_on(sam, clock)
    dev.load_map(synthetic_map())
    sam.unplug()
    clock.t += 1.0
    with pytest.raises(DeviceLostError, match="left the device list"):
        dev.read(0.0)
    dev.close()
    with pytest.raises(DeviceLostError, match="no Speck2f devkit number 0"):
        open_on(sam, clock)
    sam.replug()
    dev = open_on(sam, clock)
    dev.load_map(synthetic_map())
    clock.t += 1.0
    dev.read(0.0)


def test_devkit_chosen_by_usb_address_or_index():
    clock = FakeClock()
    sam = StandinSamna(clock=clock, devices=2)
    d = SpeckDevice.open(cfg(**{"device.speck.usb": "4:56"}), samna=sam, clock=clock)
    assert d.usb == (4, 56) and "4:56" in d.info()["detail"]
    d2 = SpeckDevice.open(cfg(**{"device.speck.index": 0}), samna=sam, clock=clock)
    assert d2.usb == (4, 55)
    with pytest.raises(DeviceLostError, match="no Speck2f devkit at USB 9:9"):
        SpeckDevice.open(cfg(**{"device.speck.usb": "9:9"}), samna=sam, clock=clock)


def test_event_tap_gets_the_raw_sensor_events():
    clock = FakeClock()
    ev = sensor_events(seconds=2)
    sam = StandinSamna(sensor=ev, clock=clock)
    dev = open_on(sam, clock)
    dev.load_map(synthetic_map())
    got = []
    dev.set_event_tap(got.append)
    assert sam.handle.model.config["dvs_layer"]["raw_monitor_enable"] is True
    clock.t += 1.0
    dev.read(0.0)
    tapped = np.concatenate(got)
    assert np.array_equal(tapped, ev[ev["t"] < 1_000_000])
    dev.set_event_tap(None)
    assert sam.handle.model.config["dvs_layer"]["raw_monitor_enable"] is False


# --- chip-check ------------------------------------------------------------------------------

def test_compare_by_hand():
    soft = np.array([[3, 1, 0], [0, 0, 0], [1, 4, 2], [2, 2, 0]])
    chip = np.array([[3, 1, 0], [0, 0, 0], [5, 4, 2], [0, 3, 0]])
    r = chip_check.compare(chip, soft)
    assert r["bins"] == 4 and r["active_bins"] == 3 and r["identical_bins"] == 2
    assert r["winners_chip"] == [0, -1, 0, 1] and r["winners_software"] == [0, -1, 1, 0]
    assert r["winner_agreement"] == pytest.approx(1 / 3)
    assert r["mean_abs_diff_per_bin"] == pytest.approx((0 + 0 + 4 + 3) / 4)
    assert r["spikes_chip"] == 18 and r["spikes_software"] == 15


def test_chip_check_on_the_standin_agrees_and_finds_a_fault():
    m = synthetic_map()
    ev = sensor_events(seconds=3, seed=4)
    for drop, agree in ((0, True), (3, False)):
        clock = FakeClock()
        sam = StandinSamna(clock=clock)
        sam.drop_every = drop
        rep = chip_check.run(cfg(), m, ev, sleep=clock.sleep, open_device=lambda c: SpeckDevice.open(
            c, samna=sam, clock=clock, sleep=clock.sleep, pass_sensor_events=False))
        assert sam.handle.model.config["dvs_layer"]["pass_sensor_events"] is False
        assert rep["bins"] == 3 and rep["spikes_software"] > 20
        if agree:
            assert rep["count_agreement"] == 1.0 and rep["winner_agreement"] == 1.0
        else:
            assert rep["spikes_chip"] < rep["spikes_software"] and rep["count_agreement"] < 1.0
        assert "standin" in chip_check.describe(rep)


def test_chip_check_without_a_devkit_exits_69(tmp_path):
    import subprocess
    import sys

    from lensd.io import mapfile
    from lensd.io.eventfiles import write_events_npz

    mapfile.save(synthetic_map(), tmp_path / "m.lensmap")
    write_events_npz(tmp_path / "e.npz", sensor_events(seconds=1))
    r = subprocess.run([sys.executable, "-m", "lensd", "chip-check", "--map", str(tmp_path / "m.lensmap"),
                        "--events", str(tmp_path / "e.npz")], capture_output=True, text=True)
    if samna_status().state == "real":
        pytest.skip("a real samna is installed here")
    assert r.returncode == 69, r.stderr
    assert "needs a Speck2f devkit" in r.stderr and "Traceback" not in r.stderr


# --- samna: missing, PyPI's loader, real ---------------------------------------------------

def _package(root, files: dict[str, str], version="0.48.6"):
    pkg = root / "samna"
    pkg.mkdir(parents=True)
    for name, text in files.items():
        (pkg / name).write_text(text)
    dist = root / f"samna-{version}.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: samna\nVersion: {version}\n")
    (dist / "RECORD").write_text("".join(f"samna/{n},,\n" for n in files))


LOADER = ("import pathlib, subprocess, sys\npathlib.Path(__file__).with_name('RAN').write_text('ran')\n"
          "subprocess.check_call([sys.executable, '-m', 'pip', 'install', 'samna'])\n")


def test_samna_missing_loader_and_real_are_told_apart_without_importing(tmp_path):
    assert samna_status([str(tmp_path)]).state == "missing"
    _package(tmp_path / "l", {"__init__.py": LOADER})
    st = samna_status([str(tmp_path / "l")])
    assert st.state == "loader" and st.version == "0.48.6"
    assert not (tmp_path / "l" / "samna" / "RAN").exists()  # its code never ran
    with pytest.raises(MissingPackageError) as e:
        import_samna(st)
    assert "samna==0.48.6" in str(e.value) and "--index-url https://gitlab.com/api/v4/projects/27423070" in str(e.value)
    _package(tmp_path / "r", {"__init__.py": "", "samna.cpython-311-x86_64-linux-gnu.so": "\0"})
    assert samna_status([str(tmp_path / "r")]).state == "real"


# --- discovery --------------------------------------------------------------------------

class UsbBackend:
    """A pyusb backend stand-in: devices by (bus, address, vid, pid, product or None)."""

    def __init__(self, devices):
        self.devices = devices

    def enumerate_devices(self):
        return list(self.devices)

    def get_device_descriptor(self, d):
        bus, addr, vid, pid, _ = d
        return types.SimpleNamespace(bLength=18, bDescriptorType=1, bcdUSB=0x300, bDeviceClass=0, bDeviceSubClass=0,
                                     bDeviceProtocol=0, bMaxPacketSize0=9, idVendor=vid, idProduct=pid, bcdDevice=1,
                                     iManufacturer=0, iProduct=2, iSerialNumber=0, bNumConfigurations=1, address=addr,
                                     bus=bus, port_number=1, port_numbers=(1,), speed=4)

    def open_device(self, d):
        import usb.core

        if d[4] is None:
            raise usb.core.USBError("Access denied (insufficient permissions)", errno=errno.EACCES)
        return d

    def close_device(self, h):
        pass

    def ctrl_transfer(self, h, bm, req, value, index, data, timeout):
        if value & 0xFF == 0:
            payload = bytes([4, 3, 0x09, 0x04])  # language ids: en-US
        else:
            s = h[4].encode("utf-16-le")
            payload = bytes([2 + len(s), 3]) + s
        data[: len(payload)] = __import__("array").array("B", payload)
        return len(payload)


REAL = lambda: SamnaStatus("real", "0.48.6", "/x/samna", "samna 0.48.6")  # noqa: E731
NOBODY = lambda: []  # noqa: E731 - the real samna lists no devkit
LOADER_ST = lambda: SamnaStatus("loader", "0.48.6", "/x/samna", "loader")  # noqa: E731


def test_no_devices_means_sim_with_the_reason():
    name, why = discovery.choose_auto(cfg(), usb_backend=UsbBackend([]), samna_probe=REAL, samna_lister=NOBODY)
    assert name == "sim" and "no SynSense devkit" in why
    assert "samna sees: no Speck2f devkit" in discovery.report(cfg(), usb_backend=UsbBackend([]), samna_probe=REAL,
                                                               samna_lister=NOBODY).describe()


def test_devkit_and_real_samna_means_speck_and_lists_what_it_found():
    be = UsbBackend([(4, 55, 0x337D, 0x5BC9, "Speck2f DevKit"), (1, 3, 0x046D, 0xC52B, "a mouse"),
                     (2, 7, 0x04B4, 0x00F3, None)])
    rep = discovery.report(cfg(), usb_backend=be, samna_probe=REAL, samna_lister=NOBODY)
    assert [(d.bus, d.address, d.vendor_id, d.product_id) for d in rep.devices] == [(2, 7, "04b4", "00f3"),
                                                                                  (4, 55, "337d", "5bc9")]
    assert rep.devices[1].product == "Speck2f DevKit"
    assert "permission denied" in rep.devices[0].problem and rep.permission_problem
    text = rep.describe()
    assert "60-lensd-speck.rules" in text and "lensd install" in text and "udevadm" in text and "USB 4:55" in text
    name, why = discovery.choose_auto(cfg(), usb_backend=be, samna_probe=REAL, samna_lister=NOBODY)
    assert name == "speck" and "samna 0.48.6" in why
    name, why = discovery.choose_auto(cfg(), usb_backend=be, samna_probe=LOADER_ST)
    assert name == "sim" and "loader" in why
    only = cfg(**{"device.speck.vendor_ids": ["152a"]})
    assert discovery.choose_auto(only, usb_backend=be, samna_probe=REAL, samna_lister=NOBODY)[0] == "sim"


def test_without_libusb_a_real_samnas_own_list_decides():
    class NoLibusb(UsbBackend):
        def enumerate_devices(self):
            import usb.core

            raise usb.core.NoBackendError("No backend available")

    be = NoLibusb([])
    rep = discovery.report(cfg(), usb_backend=be, samna_probe=LOADER_ST)
    assert "libusb" in rep.usb_problem and "apt-get install libusb-1.0-0" in rep.describe()
    assert discovery.choose_auto(cfg(), usb_backend=be, samna_probe=LOADER_ST)[0] == "sim"
    name, why = discovery.choose_auto(cfg(), usb_backend=be, samna_probe=REAL,
                                      samna_lister=lambda: ["Speck2fDevKit at USB 4:55"])
    assert name == "speck" and "samna lists Speck2fDevKit at USB 4:55" in why


# --- the daemon on the stand-in devkit -----------------------------------------------------

def test_daemon_on_the_standin_places_power_swap_unplug_and_return(tmp_path):
    """``lensd run --device speck`` in process: the speck backend on the stand-in, handed in
    as the daemon's device factory. Places and measured power on the bus, a map swap by
    rename, an unplug (status: device lost) and the devkit coming back."""
    import os
    import threading

    from lensd.bus.session import Bus
    from lensd.config import ZenohConfig
    from lensd.daemon.service import Daemon
    from lensd.io import mapfile

    a, b = synthetic_map(), synthetic_map(features=8, places=4)
    mapfile.save(a, tmp_path / "a.lensmap")
    maps = tmp_path / "maps"
    maps.mkdir()
    sam = StandinSamna(sensor=sensor_events(seconds=4, seed=2), speed=4.0)  # 4 device seconds a second
    opened = []

    def factory(c):
        dev = SpeckDevice.open(c, samna=sam, clock=sam.clock)
        opened.append(dev)
        return dev

    port = free_port()
    bus = Bus.open(ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), scouting=False))
    c = Collector(bus, "lensd/sp1/**")
    conf = load_config(None, {"robot_id": "sp1", "device.backend": "speck", "zenoh.listen": [f"tcp/127.0.0.1:{free_port()}"],
                              "zenoh.connect": [f"tcp/127.0.0.1:{port}"], "map.file": str(tmp_path / "a.lensmap"),
                              "map.dir": str(maps), "map.poll_s": 0.1, "zenoh.status_period_s": 0.3,
                              "power.period_s": 0.25, "device.speck.presence_poll_s": 0.2})
    dmn = Daemon(conf, device_factory=factory)
    th = threading.Thread(target=dmn.run, daemon=True)
    th.start()

    def status(g, pred):
        return any(k.endswith("/status") and pred(m) for k, m in g)

    try:
        assert c.wait(lambda g: sum(1 for p in places(g) if p["spikes"] > 0) >= 3, timeout=30)
        assert {p["map_id"] for p in places(c.got)} == {a.map_id}
        assert c.wait(lambda g: any(k.endswith("/power") for k, m in g), timeout=10)
        pw = [m for k, m in c.got if k.endswith("/power")]
        assert pw[0]["source"] == "speck"
        assert pw[0]["tracks"] == pytest.approx({"io": 1e-4, "ram": 2e-4, "logic": 3e-4, "vddd": 4e-4, "vdda": 5e-4})
        assert status(c.got, lambda m: m["device"]["backend"] == "speck" and m["device"]["state"] == "ok")
        # a swap: the new map goes to the chip between two bins
        mapfile.save(b, maps / ".b.tmp")
        os.rename(maps / ".b.tmp", maps / "b.lensmap")
        assert c.wait(lambda g: any(p["map_id"] == b.map_id for p in places(g)), timeout=30)
        assert sam.handle.model.config["cnn_layers"][1]["dimensions"]["output_shape"]["feature_count"] == 8
        # unplugged: the daemon says so and keeps publishing status
        sam.unplug()
        assert c.wait(lambda g: status(g, lambda m: m["device"].get("state") == "lost"
                                       and "left the device list" in (m.get("last_error") or "")), timeout=30)
        n = len(places(c.got))
        sam.replug()
        assert c.wait(lambda g: status(g, lambda m: m["device"].get("state") == "ok"
                                       and "reopened" in (m.get("last_error") or "")), timeout=30)
        assert c.wait(lambda g: len(places(g)) >= n + 3, timeout=30)  # localising again, on map b
        assert places(c.got)[-1]["map_id"] == b.map_id
    finally:
        dmn.stop_requested.set()
        th.join(timeout=10)
        bus.close()
    assert not th.is_alive()
    assert len(opened) == 2 and opened[0]._closed


def test_hot_pixel_filter_gets_the_slow_clock_it_needs():
    clock = FakeClock()
    sam = StandinSamna(clock=clock)
    dev = open_on(sam, clock)
    m = synthetic_map()
    dev.load_map(m)
    assert sam.handle.io.slow_clk is False  # nothing needs it
    m.preprocessing = dataclasses.replace(m.preprocessing, hot_pixel_hz=100.0)
    dev.load_map(m)
    f = sam.handle.model.config["dvs_filter"]
    assert f["hot_pixel_filter_enable"] and f["threshold"] == 10  # 100 Hz at 10 Hz ticks
    assert sam.handle.io.slow_clk is True and sam.handle.io.slow_clk_hz == 10


def test_real_pyusb_lists_only_the_configured_vendors():
    import usb.backend.libusb1

    if usb.backend.libusb1.get_backend() is None:
        pytest.skip("libusb 1.0 is not installed here (apt-get install libusb-1.0-0)")
    ids = ("337d", "04b4", "152a")
    devs, problem = discovery.list_usb(ids)
    assert problem is None
    assert all(d.vendor_id in ids for d in devs)  # on this project's machines: none at all
    name, why = discovery.choose_auto(cfg(), samna_probe=LOADER_ST)
    assert name == "sim" and why.startswith("auto: ")


def test_chip_check_with_samna_but_no_devkit_says_so():
    sam = StandinSamna(devices=0)
    with pytest.raises(chip_check.DeviceError, match="needs a Speck2f devkit.*no Speck2f devkit number 0") as e:
        chip_check.run(cfg(), synthetic_map(), sensor_events(seconds=1),
                       open_device=lambda c: SpeckDevice.open(c, samna=sam, pass_sensor_events=False))
    assert e.value.exit_code == 69


def test_a_board_that_fails_while_opening_is_released():
    clock = FakeClock()
    sam = StandinSamna(clock=clock)
    plain_open = sam.device.open_device

    def open_then_break(info):
        h = plain_open(info)

        def broken():
            raise RuntimeError("power monitor unavailable")

        h.get_power_monitor = broken
        return h

    sam.device.open_device = open_then_break
    with pytest.raises(DeviceLostError, match="power monitor unavailable"):
        open_on(sam, clock)
    assert not sam.opened  # closed again: the next open is not handed a half-set-up handle
