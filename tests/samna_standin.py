"""A stand-in with samna's shape: the subset lensd's speck backend uses, handed in to it.

It is not samna. It follows ``../shared/docs/speck2f-samna-ros2.md`` part 1: device
listing and opening, a strict ``SpeckConfiguration`` tree (an unknown field is an
AttributeError, as on samna's bound objects), ``validate_configuration``, event graphs
with the built-in type filter, the stop watch, the power monitor and the input node.
Its "silicon" reads the applied configuration with convolution arithmetic
(:func:`lensd.devices.speck_config.read_back`) and runs it on the software Speck, so it
plays back the spikes a chip configured that way would give; power samples come from a
per-channel table. Tests make it fail on demand (``fail_next``), leave the device list
(``unplug``) and come back (``replug``), and can make its chip disagree (``drop_every``).
"""
from __future__ import annotations

import time
import types
from typing import Callable

import numpy as np

from lensd.core.chip import ChipNetwork, SoftSpeck
from lensd.devices.speck_config import N_CORES, read_back

SPIKE_T = "speck2f::event::Spike"
DVS_T = "speck2f::event::DvsEvent"


class Strict:
    """A samna-like bound object: only its own fields may be set."""

    def __init__(self, **fields):
        object.__setattr__(self, "_fields", fields)

    def __getattr__(self, name):
        f = object.__getattribute__(self, "_fields")
        if name in f:
            return f[name]
        raise AttributeError(f"{type(self).__name__} has no field {name!r}")

    def __setattr__(self, name, value):
        if name not in self._fields:
            raise AttributeError(f"samna object has no field {name!r}")
        if isinstance(self._fields[name], Strict):
            raise TypeError(f"{name} is an object; set its fields")
        self._fields[name] = value

    def as_dict(self):
        out = {}
        for k, v in self._fields.items():
            if isinstance(v, Strict):
                out[k] = v.as_dict()
            elif isinstance(v, list) and v and isinstance(v[0], Strict):
                out[k] = [x.as_dict() for x in v]
            else:
                out[k] = v
        return out


def _xy(x=0, y=0):
    return Strict(x=x, y=y)


def _shape():
    return Strict(size=_xy(), feature_count=1)


def speck_configuration():
    dvs = Strict(merge=False, on_channel=True, off_channel=True, origin=_xy(), cut=_xy(127, 127), pooling=_xy(1, 1),
                 mirror=_xy(False, False), mirror_diagonal=False, pass_sensor_events=True,
                 destinations=[Strict(layer=0, enable=False) for _ in range(2)], monitor_enable=False,
                 raw_monitor_enable=False)
    filt = Strict(enable=False, hot_pixel_filter_enable=False, threshold=0, filter_size=_xy(), internal_slow_clk=False)
    cores = [Strict(dimensions=Strict(input_shape=_shape(), output_shape=_shape(), padding=_xy(), stride=_xy(1, 1),
                                      kernel_size=1),
                    weights=[], biases=[], leak_enable=False, threshold_high=0, threshold_low=-32768,
                    return_to_zero=False, neurons_initial_value=[], monitor_enable=False,
                    destinations=[Strict(layer=0, enable=False, pooling=1, feature_shift=0) for _ in range(2)])
             for _ in range(N_CORES)]
    return Strict(dvs_layer=dvs, dvs_filter=filt, cnn_layers=cores, readout=Strict(enable=False))


def validate_configuration(cfg) -> tuple[bool, str]:
    for i, c in enumerate(cfg.cnn_layers):
        w = np.asarray(c.weights) if c.weights else np.zeros(0)
        if w.size and (w.min() < -128 or w.max() > 127):
            return False, f"cnn_layers[{i}]: weights out of int8 range"
        if c.dimensions.kernel_size > 16:
            return False, f"cnn_layers[{i}]: kernel size {c.dimensions.kernel_size} > 16"
        if not -32768 <= c.threshold_high <= 32767:
            return False, f"cnn_layers[{i}]: threshold_high out of range"
    return True, ""


class Event:
    def __init__(self, type_name: str, **kw):
        self.type_name = type_name
        self.__dict__.update(kw)


class Sink:
    def __init__(self, owner):
        self.owner, self.buf = owner, []

    def push(self, evs):
        self.buf.extend(evs)

    def get_events(self):
        self.owner._tick("get_events")
        out, self.buf = self.buf, []
        return out


class TypeFilter:
    def __init__(self):
        self.desired = None

    def set_desired_type(self, t):
        self.desired = t


class Graph:
    def __init__(self, owner):
        self.owner, self.running = owner, False

    def sequential(self, nodes):
        made = [TypeFilter() if n == "Speck2fOutputEventTypeFilter" else n for n in nodes]
        src, dst = made[0], made[-1]
        filt = made[1] if len(made) == 3 else None
        if isinstance(src, InputSource):
            src.target = dst
        else:
            src.subscribe(lambda evs: dst.push([e for e in evs if filt is None or e.type_name == filt.desired]))
        return made

    def start(self):
        self.running = True

    def stop(self):
        self.running = False


class Source:
    def __init__(self):
        self.subs = []

    def subscribe(self, fn):
        self.subs.append(fn)

    def emit(self, evs):
        for fn in self.subs:
            fn(evs)


class InputSource:
    def __init__(self):
        self.target = None

    def write(self, evs):
        self.target.receive(list(evs))


class Silicon:
    """The stand-in's chip: the applied configuration, read back and run event by event."""

    def __init__(self, owner):
        self.o = owner
        self.source = Source()
        self.sink = self  # get_model_sink_node()
        self.config = None
        self.written: list = []
        self.t_done = 0
        self._sensor_i = 0

    def receive(self, evs):
        self.written.extend(evs)

    def apply_configuration(self, cfg):
        self.o._tick("apply_configuration")
        d = cfg.as_dict()
        cores = [dict(c, core=i, name=f"core{i}") for i, c in enumerate(d["cnn_layers"])]
        desc = {"dvs_layer": d["dvs_layer"], "cnn_layers": [c for c in cores if c["weights"]],
                "lensd": {"sensor_size": [128, 128]}}
        lut, layers = read_back(desc)
        chip = ChipNetwork.from_layers(layers)
        self.config = d
        self.lut = lut.ravel()
        self.soft = SoftSpeck(chip)  # states start from zero, as neurons_initial_value says
        self.out_core = next(c["core"] for c in desc["cnn_layers"] if c["monitor_enable"])
        self.applied += 1
        self.t_done = (self.o.stopwatch_us() // 20_000) * 20_000  # resume on the step grid

    applied = 0

    def run_to(self, t_us: int):
        if self.config is None:
            return
        t1 = (t_us // 20_000) * 20_000  # whole software-Speck steps
        if t1 <= self.t_done:
            return
        dvs = self.config["dvs_layer"]
        if dvs["pass_sensor_events"]:
            ev = self.o.sensor_window(self.t_done, t1)
            ts, xs, ys, ps = ev["t"], ev["x"], ev["y"], ev["p"]
        else:
            n = 0  # written in time order: the due ones are a prefix
            while n < len(self.written) and self.written[n].timestamp < t1:
                n += 1
            due, self.written = self.written[:n], self.written[n:]
            ts = np.array([e.timestamp for e in due], np.int64)
            xs = np.array([e.x for e in due], np.int64)
            ys = np.array([e.y for e in due], np.int64)
            ps = np.array([int(e.p) for e in due], np.int64)
            order = np.argsort(ts, kind="stable")
            ts, xs, ys, ps = ts[order], xs[order], ys[order], ps[order]
        if dvs["raw_monitor_enable"] and len(ts):
            self.source.emit([Event(DVS_T, x=int(x), y=int(y), p=bool(p), timestamp=int(t))
                              for t, x, y, p in zip(ts, xs, ys, ps)])
        idx = self.lut[ys.astype(np.int64) * 128 + xs] if len(ts) else np.zeros(0, np.int64)
        keep = idx >= 0
        spikes = self.soft.feed(ts[keep], idx[keep])
        evs = [Event(SPIKE_T, layer=self.out_core, x=0, y=0, feature=int(p), timestamp=int(t))
               for t, p in zip(spikes["t"], spikes["place"])]
        if self.o.drop_every:
            evs = [e for i, e in enumerate(evs) if i % self.o.drop_every]
        self.source.emit(evs)
        self.t_done = t1


class PowerMonitor:
    def __init__(self, owner):
        self.o, self.source, self.rate, self.n = owner, Source(), None, 0

    def get_source_node(self):
        return self.source

    def start_auto_power_measurement(self, rate):
        self.rate, self.n = float(rate), 0
        return self.rate

    def stop_auto_power_measurement(self):
        self.rate = None

    def run_to(self, t_us):
        if self.rate is None:
            return
        due = int(t_us * self.rate / 1e6)
        evs = []
        for k in range(self.n, due):
            ts = int(k * 1e6 / self.rate)
            evs += [Event("PowerMeasurement", channel=c, value=float(w), timestamp=ts)
                    for c, w in enumerate(self.o.power_w)]
        self.n = max(self.n, due)
        self.source.emit(evs)


class StopWatch:
    def __init__(self, owner):
        self.o = owner

    def reset(self):
        self.o._t_sw0 = self.o.clock()

    def start(self):
        self.o.sw_running = True

    def stop(self):
        self.o.sw_running = False


class IoModule:
    def __init__(self):
        self.slow_clk_hz, self.slow_clk = None, False

    def set_slow_clk_rate(self, hz):
        self.slow_clk_hz = hz

    def set_slow_clk(self, on):
        self.slow_clk = on


class Handle:
    def __init__(self, owner, info):
        self.o, self.info = owner, info
        self.model = Silicon(owner)
        self.pm = PowerMonitor(owner)
        self.sw = StopWatch(owner)
        self.io = IoModule()

    def get_model(self):
        return self.model

    def get_model_source_node(self):
        return self.model.source

    def get_model_sink_node(self):
        return self.model

    def get_power_monitor(self):
        return self.pm

    def get_stop_watch(self):
        return self.sw

    def get_io_module(self):
        return self.io


class StandinSamna:
    """``samna`` as far as lensd uses it. ``sensor`` (EVENT_DTYPE, looped) is what the
    devkit's camera sees; ``power_w`` the watts per power channel; ``speed`` scales its
    clock (hand ``standin.clock`` to the device too)."""

    __version__ = "standin"

    def __init__(self, sensor: np.ndarray | None = None, power_w=(1e-4, 2e-4, 3e-4, 4e-4, 5e-4), speed: float = 1.0,
                 clock: Callable[[], float] | None = None, devices: int = 1):
        self._base = time.monotonic()
        self._clock = clock
        self.speed = speed
        self.sensor = sensor
        self.sensor_dur = int(np.ceil((int(sensor["t"][-1]) + 1) / 1e6) * 1e6) if sensor is not None and len(sensor) else 1
        self.power_w = list(power_w)
        self.drop_every = 0
        self.infos = [types.SimpleNamespace(serial_number="", usb_bus_number=4, usb_device_address=55 + i,
                                            logic_version=0, device_type_name="Speck2fDevKit") for i in range(devices)]
        self.infos.append(types.SimpleNamespace(serial_number="", usb_bus_number=1, usb_device_address=2,
                                                logic_version=0, device_type_name="DVXplorer"))
        self.present = True
        self.handles: list[Handle] = []
        self.opened: list[Handle] = []
        self._fail: dict[str, str] = {}
        self._t_sw0 = self.clock()
        self.sw_running = False
        self.rejects: str | None = None
        self.device = types.SimpleNamespace(get_all_devices=self._all, get_unopened_devices=self._unopened,
                                            get_opened_devices=lambda: [h.info for h in self.opened],
                                            open_device=self._open, close_device=self._close)
        self.speck2f = types.SimpleNamespace(
            configuration=types.SimpleNamespace(SpeckConfiguration=speck_configuration),
            validate_configuration=self._validate,
            event=types.SimpleNamespace(DvsEvent=lambda: Event(DVS_T, x=0, y=0, p=False, timestamp=0),
                                        Spike=lambda **kw: Event(SPIKE_T, **kw)))
        self.graph = types.SimpleNamespace(EventFilterGraph=lambda: Graph(self), sink_from=self._sink_from)

    # time ------------------------------------------------------------------------------
    def clock(self) -> float:
        if self._clock is not None:
            return self._clock()
        now = time.monotonic()
        return self._base + (now - self._base) * self.speed

    def stopwatch_us(self) -> int:
        return int((self.clock() - self._t_sw0) * 1e6) if self.sw_running else 0

    def sensor_window(self, t0, t1):
        from lensd.core.events import EVENT_DTYPE

        if self.sensor is None:
            return np.zeros(0, EVENT_DTYPE)
        parts, start = [], t0
        while start < t1:
            lap, off = divmod(start, self.sensor_dur)
            end = min(self.sensor_dur, off + (t1 - start))
            a, b = np.searchsorted(self.sensor["t"], [off, end])
            part = self.sensor[a:b].copy()
            part["t"] += lap * self.sensor_dur
            parts.append(part)
            start += end - off
        return np.concatenate(parts)

    def _tick(self, what):
        if what in self._fail:
            raise RuntimeError(self._fail.pop(what))
        if not self.present:
            return
        t = self.stopwatch_us()
        for h in self.opened:
            h.model.run_to(t)
            h.pm.run_to(t)

    # faults ----------------------------------------------------------------------------
    def fail_next(self, what: str, message: str = "USB transfer failed") -> None:
        self._fail[what] = message

    def unplug(self):
        self.present = False
        self.opened = []

    def replug(self):
        self.present = True

    # samna.device ----------------------------------------------------------------------
    def _all(self):
        return list(self.infos) if self.present else [i for i in self.infos if i.device_type_name == "DVXplorer"]

    def _unopened(self):
        return [i for i in self._all() if all(h.info is not i for h in self.opened)]

    def _open(self, info):
        if not self.present or info not in self._all():
            raise RuntimeError("Device not found")
        for h in self.opened:
            if h.info is info:
                return h
        h = Handle(self, info)
        self.handles.append(h)
        self.opened.append(h)
        return h

    def _close(self, h):
        if h in self.opened:
            self.opened.remove(h)

    def _validate(self, cfg):
        if self.rejects:
            return False, self.rejects
        return validate_configuration(cfg)

    def _sink_from(self, node):
        s = Sink(self)
        node.subscribe(s.push)
        return s

    # node classes, by samna's names ---------------------------------------------------------
    def BasicSinkNode_speck2f_event_output_event(self):  # noqa: N802 - samna's name
        return Sink(self)

    def BasicSourceNode_speck2f_event_input_event(self):  # noqa: N802
        return InputSource()

    @property
    def handle(self) -> Handle:
        return self.handles[-1]


