"""The ``speck`` backend: a Speck2f devkit through SynSense's samna. A thin adapter.

Everything the chip computes is decided by :mod:`lensd.devices.speck_config` (pure, tested);
this module only opens the board, hands samna that configuration, and turns samna's
events into lensd's. The ``samna`` module is handed in (tests pass a stand-in with samna's
shape); the real one is imported only in :meth:`SpeckDevice.open`, and never if the
installed ``samna`` is PyPI's loader, whose first import runs pip (see :func:`samna_status`).

None of this has run on a devkit yet: every samna call follows
``../shared/docs/speck2f-samna-ros2.md`` part 1, and each uncertain one is a named constant
or a small function here, with the tag from that document.
"""
from __future__ import annotations

import importlib.machinery
import importlib.metadata
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from lensd.core.chip import SPIKE_DTYPE
from lensd.devices import speck_config
from lensd.devices.base import (
    SPECK2F_POWER_TRACKS,
    Device,
    DeviceError,
    DeviceLostError,
    DeviceMapError,
    PowerReading,
)
from lensd.errors import MissingPackageError, describe

if TYPE_CHECKING:
    from lensd.config import Config, SpeckConfig
    from lensd.io.mapfile import PlaceMap

#: SynSense's own package index, where the real samna lives [RUN/3P, doc 1f]
SAMNA_INDEX = "https://gitlab.com/api/v4/projects/27423070/packages/pypi/simple"
#: devkits lensd drives: ``device_type_name`` starts with this [3P LENS; SRC sinabs io.py]
DEVICE_TYPE_PREFIX = "Speck2f"
#: the built-in graph nodes, by name [DOC/3P, doc 1c]
NODE_TYPE_FILTER = "Speck2fOutputEventTypeFilter"
SPIKE_TYPE = "speck2f::event::Spike"  # [DOC]
DVS_EVENT_TYPE = "speck2f::event::DvsEvent"  # [UNC] by analogy with the Spike type string
#: power monitor channels of the Speck2f devkit, in lensd's track names [DOC power_monitoring.ipynb]
POWER_CHANNELS = dict(enumerate(SPECK2F_POWER_TRACKS))  # 0 io, 1 ram, 2 logic, 3 vddd, 4 vdda


# --- is samna there, and is it the real one? -------------------------------------------------

@dataclass(frozen=True)
class SamnaStatus:
    state: str  # "missing" | "loader" | "real"
    version: str
    location: str
    detail: str

    @property
    def install_command(self) -> str:
        """The one command that installs the real samna (over PyPI's loader, if that is there)."""
        if self.state == "loader":
            pin = f"=={self.version}" if self.version else ""
            return f"pip install --force-reinstall 'samna{pin}' --index-url {SAMNA_INDEX}"
        return f"pip install samna --index-url {SAMNA_INDEX}"


_NATIVE = (".so", ".pyd", ".dylib")


def samna_status(search_path: list[str] | None = None) -> SamnaStatus:
    """Whether ``samna`` is installed and real, found without importing it.

    PyPI's ``samna`` is a 15 kB pure-Python loader whose first import pip-installs the real
    package from SynSense's index [RUN, doc 1f]. The real package carries compiled
    extensions; the loader has none. So: find the package's directory and look for a
    native module in it (or in the installed distribution's file list). ``search_path``
    (default ``sys.path``) is for tests.
    """
    spec = importlib.machinery.PathFinder.find_spec("samna", search_path)
    if spec is None:
        return SamnaStatus("missing", "", "", "samna is not installed")
    dirs = list(spec.submodule_search_locations or [])
    where = dirs[0] if dirs else (spec.origin or "")
    version = ""
    native = False
    try:
        dists = importlib.metadata.distributions(path=search_path) if search_path is not None else importlib.metadata.distributions()
        for dist in dists:
            if (dist.metadata.get("Name") or "").lower() != "samna":
                continue
            version = dist.version or ""
            native = any(str(f).endswith(_NATIVE) for f in (dist.files or ()))
            break
    except Exception:  # noqa: BLE001 - a damaged metadata directory: fall back to the files
        pass
    if not native:
        for d in dirs:
            p = Path(d)
            native = any(f.suffix in _NATIVE or ".so." in f.name for f in p.rglob("*") if f.is_file())
            if native:
                break
        if not dirs and spec.origin and spec.origin.endswith(_NATIVE):
            native = True
    if native:
        return SamnaStatus("real", version, where, f"samna {version or '(version unknown)'} at {where}")
    return SamnaStatus("loader", version, where,
                       f"the samna at {where} is PyPI's loader (no compiled modules): importing it would run pip")


def import_samna(status: SamnaStatus | None = None):
    """The real samna module, or a :class:`MissingPackageError` with the install command."""
    st = status or samna_status()
    if st.state == "missing":
        raise MissingPackageError("the speck backend needs SynSense's samna, which is not installed: "
                                  + st.install_command)
    if st.state == "loader":
        raise MissingPackageError(f"{st.detail}; lensd will not run pip inside the daemon. Install the real "
                                  f"package once: {st.install_command}")
    import samna  # noqa: PLC0415 - the real package, checked above

    return samna


# --- samna calls whose exact form is uncertain: one function each -----------------------

def start_stop_watch(sw: Any) -> None:
    """Reset the FPGA stop watch to 0 and start it (µs). [SRC sinabs 3.x: reset(), start()];
    older code uses ``set_enable_value(True)`` [DOC notebooks, 3P LENS]."""
    if hasattr(sw, "start"):
        if hasattr(sw, "reset"):
            sw.reset()
        sw.start()
    else:
        sw.set_enable_value(True)


def stop_stop_watch(sw: Any) -> None:
    if hasattr(sw, "stop"):
        sw.stop()
    else:
        sw.set_enable_value(False)


def set_slow_clock(handle: Any, hz: float | None) -> None:
    """The board's slow clock (leak, hot-pixel filter) [DOC leak_neuron.ipynb]."""
    if hz:
        io = handle.get_io_module()
        io.set_slow_clk_rate(int(round(hz)))
        io.set_slow_clk(True)


def _usb(info: Any) -> tuple[int, int]:
    return int(info.usb_bus_number), int(info.usb_device_address)


def speck_devkits(samna: Any) -> list[Any]:
    """samna's Speck2f devkits, sorted by USB (bus, address) as sinabs sorts them."""
    infos = list(samna.device.get_all_devices())
    return sorted((i for i in infos if str(i.device_type_name).startswith(DEVICE_TYPE_PREFIX)), key=_usb)


def find_devkit(samna: Any, scfg: "SpeckConfig") -> Any:
    """The ``DeviceInfo`` the configuration names (``usb`` BUS:ADDRESS, else ``index``)."""
    kits = speck_devkits(samna)
    seen = ", ".join(f"{i.device_type_name} at {_usb(i)[0]}:{_usb(i)[1]}" for i in kits) or "none"
    if scfg.usb:
        bus, addr = (int(x) for x in scfg.usb.split(":"))
        for i in kits:
            if _usb(i) == (bus, addr):
                return i
        raise DeviceLostError(f"no Speck2f devkit at USB {scfg.usb} (samna lists: {seen})")
    if scfg.index >= len(kits):
        raise DeviceLostError(f"no Speck2f devkit number {scfg.index} (samna lists: {seen})")
    return kits[scfg.index]


# --- the device ------------------------------------------------------------------------------

class SpeckDevice(Device):
    """A Speck2f devkit running a place map; output spikes of the place layer only.

    Device time is the board's stop watch (µs from 0 at open). The watermark is that clock
    as the host sees it, ``device.speck.latency_ms`` behind, and never behind a timestamp
    already seen; every samna exception, and the devkit leaving samna's device list, is a
    :class:`DeviceLostError` (the daemon reports it, then reopens through its factory).
    """

    backend = "speck"

    def __init__(self, samna: Any, info: Any, scfg: "SpeckConfig", *, clock: Callable[[], float] = time.monotonic,
                 pass_sensor_events: bool = True, sleep: Callable[[float], None] = time.sleep):
        self.samna = samna
        self.info_ = info
        self.scfg = scfg
        self.usb = _usb(info)
        self.pass_sensor_events = pass_sensor_events
        self._clock = clock
        self._sleep = sleep
        self._closed = False
        self._tap: Callable[[np.ndarray], None] | None = None
        self._desc: dict | None = None
        self._map: "PlaceMap | None" = None
        self._graphs: list[Any] = []
        self._spike_sink = self._tap_sink = self._power_sink = self._input = None
        self._inputs = self._outputs = self._late = 0
        self._wm = 0
        self.warnings: list[str] = []
        self._t_presence = clock()
        self.handle = None
        try:
            self.handle = samna.device.open_device(info)
            self.model = self.handle.get_model()
            self._sw = self.handle.get_stop_watch()
            start_stop_watch(self._sw)
            self._t0 = clock()  # host time of stop-watch zero
            if scfg.power_monitor:
                self._pm = self.handle.get_power_monitor()
                self._power_sink = samna.graph.sink_from(self._pm.get_source_node())
                self._pm.start_auto_power_measurement(float(scfg.power_rate_hz))
            else:
                self._pm = None
        except Exception as e:  # noqa: BLE001 - samna raises RuntimeError and friends
            if self.handle is not None:  # opened, then failed: do not leave it held by this process
                try:
                    samna.device.close_device(self.handle)
                except Exception:  # noqa: BLE001
                    pass
            if isinstance(e, DeviceError):
                raise
            raise DeviceLostError(f"cannot open the Speck2f devkit at USB {self.usb[0]}:{self.usb[1]}: {describe(e)}") from None

    @classmethod
    def open(cls, cfg: "Config", *, samna: Any = None, clock: Callable[[], float] = time.monotonic,
             pass_sensor_events: bool = True, sleep: Callable[[float], None] = time.sleep) -> "SpeckDevice":
        """Open the configured devkit (``device.speck``); ``samna`` is imported only when not
        handed in."""
        samna = samna if samna is not None else import_samna()
        try:
            info = find_devkit(samna, cfg.device.speck)
        except DeviceError:
            raise
        except Exception as e:  # noqa: BLE001
            raise DeviceLostError(f"samna cannot list devices: {describe(e)}") from None
        return cls(samna, info, cfg.device.speck, clock=clock, pass_sensor_events=pass_sensor_events, sleep=sleep)

    # -- configuration -------------------------------------------------------------------

    def _samna_call(self, what: str, fn: Callable[[], Any]) -> Any:
        if self._closed:
            raise DeviceLostError("device closed")
        try:
            return fn()
        except DeviceError:
            raise
        except Exception as e:  # noqa: BLE001
            raise DeviceLostError(f"samna {what}: {describe(e)}") from None

    def _configure(self, desc: dict) -> None:
        s = self.samna
        base = self._samna_call("SpeckConfiguration", s.speck2f.configuration.SpeckConfiguration)
        try:
            scfg = speck_config.apply_to(base, desc)
        except Exception as e:  # noqa: BLE001 - a field this samna does not have, a bad value
            raise DeviceMapError(f"samna's SpeckConfiguration does not take this configuration: {describe(e)}") from None
        ok, msg = self._samna_call("validate_configuration", lambda: s.speck2f.validate_configuration(scfg))
        if not ok:
            raise DeviceMapError(f"samna refused the configuration: {msg}")
        if msg:
            self.warnings.append(f"samna validator: {msg}")
        self._samna_call("apply_configuration", lambda: self.model.apply_configuration(scfg))
        self._samna_call("slow clock", lambda: set_slow_clock(self.handle, desc["lensd"]["slow_clock_hz"]))
        self._desc = desc
        self._build_graphs()

    def _build_graphs(self) -> None:
        s = self.samna

        def build():
            for g in self._graphs:
                g.stop()
            self._graphs = []
            src = self.handle.get_model_source_node()
            g = s.graph.EventFilterGraph()
            _, filt, self._spike_sink = g.sequential([src, NODE_TYPE_FILTER, s.BasicSinkNode_speck2f_event_output_event()])
            filt.set_desired_type(SPIKE_TYPE)
            self._graphs.append(g)
            if self._tap is not None:
                gt = s.graph.EventFilterGraph()
                _, ft, self._tap_sink = gt.sequential([src, NODE_TYPE_FILTER, s.BasicSinkNode_speck2f_event_output_event()])
                ft.set_desired_type(DVS_EVENT_TYPE)
                self._graphs.append(gt)
            else:
                self._tap_sink = None
            if not self.pass_sensor_events:
                gi = s.graph.EventFilterGraph()
                self._input, _ = gi.sequential([s.BasicSourceNode_speck2f_event_input_event(), self.handle.get_model_sink_node()])
                self._graphs.append(gi)
            for gr in self._graphs:
                gr.start()
            self._spike_sink.get_events()  # spikes of whatever ran before: not this map's

        self._samna_call("graph", build)

    def load_map(self, m: "PlaceMap") -> None:
        """Validate ``m``'s configuration with samna, then apply it (neuron states start from
        zero). A refused map raises :class:`DeviceMapError` and leaves the old one running."""
        desc = speck_config.build_config(m, pass_sensor_events=self.pass_sensor_events, raw_monitor=self._tap is not None)
        self._configure(desc)
        self._map = m

    @property
    def configuration(self) -> dict | None:
        """The configuration now on the chip (``speck_config`` form)."""
        return self._desc

    # -- reading -------------------------------------------------------------------------

    def now_us(self) -> int:
        """The stop watch as the host sees it."""
        return int((self._clock() - self._t0) * 1e6)

    def _check_presence(self) -> None:
        now = self._clock()
        if now - self._t_presence < self.scfg.presence_poll_s:
            return
        self._t_presence = now
        def listed():  # an open board may be listed as opened only [3P LENS falls back to it]
            d = self.samna.device
            out = list(d.get_all_devices())
            if hasattr(d, "get_opened_devices"):
                out += list(d.get_opened_devices())
            return out

        infos = self._samna_call("device list", listed)
        if not any(_usb(i) == self.usb and str(i.device_type_name).startswith(DEVICE_TYPE_PREFIX) for i in infos):
            raise DeviceLostError(f"the Speck2f devkit at USB {self.usb[0]}:{self.usb[1]} left the device list")

    def read(self, timeout_s: float) -> tuple[np.ndarray, int]:
        if self._closed:
            raise DeviceLostError("device closed")
        if self._desc is None:
            raise DeviceError("no map loaded")
        self._check_presence()
        core = self._desc["lensd"]["output_core"]
        deadline = self._clock() + max(timeout_s, 0.0)
        evs: list = []
        while True:
            got = self._samna_call("get_events", self._spike_sink.get_events)
            evs.extend(got)
            if evs or self._clock() >= deadline:
                break
            self._sleep(min(0.01, max(deadline - self._clock(), 0.0)))
        if self._tap_sink is not None:
            raw = self._samna_call("get_events", self._tap_sink.get_events)
            if raw and self._tap is not None:
                self._tap(dvs_to_events(raw))
        spikes = spikes_from_samna(evs, core)
        if len(spikes):
            # the host clock may run behind the stop watch: never behind what it reported
            self._t0 = min(self._t0, self._clock() - int(spikes["t"].max()) / 1e6)
            self._late += int((spikes["t"] < self._wm).sum())
        self._outputs += len(spikes)
        self._wm = max(self._wm, self.now_us() - int(self.scfg.latency_ms * 1000))
        return spikes, self._wm

    def write_events(self, ev: np.ndarray, offset_us: int = 0) -> int:
        """Write sensor events (``EVENT_DTYPE``) into the DVS layer through samna's input
        node, timestamps ``t + offset_us`` against the stop watch (the chip releases each
        when the stop watch reaches it [DOC]). Needs ``pass_sensor_events=False``."""
        if self._input is None:
            raise DeviceError("open the device with pass_sensor_events=False to write events")
        s = self.samna

        def make():
            out = []
            for t, x, y, p in zip((ev["t"] + offset_us).tolist(), ev["x"].tolist(), ev["y"].tolist(), ev["p"].tolist()):
                e = s.speck2f.event.DvsEvent()
                e.x, e.y, e.p, e.timestamp = x, y, bool(p), t
                out.append(e)
            self._input.write(out)

        self._samna_call("write", make)
        self._inputs += len(ev)
        return len(ev)

    def power(self) -> PowerReading | None:
        """Mean watts per track over the samples since the last call [DOC]. Samples come in
        bursts [3P/UNC], so this averages them; it never integrates over timestamps."""
        if self._power_sink is None:
            return None
        evs = self._samna_call("power", self._power_sink.get_events)
        tracks = power_means(evs)
        return PowerReading(tracks, "speck") if tracks else None

    def set_event_tap(self, tap: Callable[[np.ndarray], None] | None) -> None:
        """Raw sensor events (``raw_monitor_enable`` [DOC]) to ``tap`` while the chip goes on
        localising. Turning the tap on or off re-applies the configuration (states restart)."""
        was = self._tap is not None
        self._tap = tap
        if (tap is not None) != was and self._map is not None:
            self.load_map(self._map)

    def info(self) -> dict:
        name = str(getattr(self.info_, "device_type_name", "Speck2f"))
        return {"backend": "speck", "name": name,
                "detail": f"USB {self.usb[0]}:{self.usb[1]}, samna {getattr(self.samna, '__version__', '?')}"}

    def stats(self) -> dict:
        return {"input_events": self._inputs, "output_spikes": self._outputs, "late_spikes": self._late}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for step in (lambda: [g.stop() for g in self._graphs],
                     lambda: self._pm.stop_auto_power_measurement() if self._pm is not None else None,
                     lambda: stop_stop_watch(self._sw),
                     lambda: self.samna.device.close_device(self.handle)):
            try:
                step()
            except Exception:  # noqa: BLE001 - a vanished board cannot be closed cleanly
                pass


# --- samna events -> lensd arrays (pure) -----------------------------------------------------

def spikes_from_samna(evs: list, core: int) -> np.ndarray:
    """``Spike`` events of ``core`` -> ``SPIKE_DTYPE`` (t = timestamp µs, place = feature)."""
    sel = [(int(e.timestamp), int(e.feature)) for e in evs if getattr(e, "layer", None) == core]
    out = np.zeros(len(sel), SPIKE_DTYPE)
    if sel:
        a = np.asarray(sel, dtype=np.int64)
        out["t"], out["place"] = a[:, 0], a[:, 1]
        out = out[np.argsort(out["t"], kind="stable")]
    return out


def dvs_to_events(evs: list) -> np.ndarray:
    """``DvsEvent`` (x, y, p, timestamp) -> ``lensd.core.events.EVENT_DTYPE``."""
    from lensd.core.events import EVENT_DTYPE

    out = np.zeros(len(evs), EVENT_DTYPE)
    if evs:
        a = np.asarray([(int(e.timestamp), int(e.x), int(e.y), int(bool(e.p))) for e in evs], dtype=np.int64)
        out["t"], out["x"], out["y"], out["p"] = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    return out


def power_means(evs: list) -> dict[str, float]:
    """Mean ``value`` (watts) per channel of ``PowerMeasurement`` events, by track name."""
    sums: dict[int, list[float]] = {}
    for e in evs:
        ch = getattr(e, "channel", None)
        if ch in POWER_CHANNELS:
            sums.setdefault(ch, []).append(float(e.value))
    return {POWER_CHANNELS[c]: float(np.mean(v)) for c, v in sorted(sums.items())}


__all__ = ["SpeckDevice", "SamnaStatus", "samna_status", "import_samna", "find_devkit", "speck_devkits",
           "spikes_from_samna", "dvs_to_events", "power_means"]
