"""The daemon's configuration: one TOML file, every key optional, checked strictly.

Why strict: a robot that silently ignores ``[matcher] topk = 3`` (a typo) runs for a
week with the wrong setting. So unknown keys, wrong types (``true`` where an integer is
due: a bool is not an int here) and out-of-range values are all :class:`ConfigError`,
whose message names the dotted key, the value and what is allowed. The daemon exits
with :data:`EX_CONFIG` (78, sysexits.h; systemd shows it as ``status=78/CONFIG``).

Why a frozen dataclass tree: the daemon hands sections to the adapters that need them
(``cfg.zenoh`` to :class:`lensd.bus.session.Bus`, ``cfg.matcher`` to the matcher) and nothing
can change them behind its back; a reload builds a new tree and swaps it.

The schema is the dataclasses themselves: a field's type annotation is its TOML type
and its ``metadata`` holds the constraint, so the defaults, the checks and the
documentation in ``config/lensd.toml`` cannot drift apart without a test failing.
"""
from __future__ import annotations

import difflib
import math
import os
import re
import socket
import sys
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from lensd.core.text import is_utf8
from lensd.errors import EX_CONFIG, LensdError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib


DEFAULT_CONFIG_PATH = Path("/etc/lensd/lensd.toml")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""The daemon's default zenoh endpoint: loopback only, zenoh's usual port."""

_ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_PREFIX_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
_ENDPOINT_RE = re.compile(
    r"^(?P<proto>tcp|udp|tls|quic)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})$"
)
RESERVED_ROBOT_IDS = frozenset({"all"})
"""``lensd watch all`` means every robot, so no robot may be called that."""


class ConfigError(LensdError, ValueError):
    """A configuration value (or the file itself) is not acceptable (exit 78).

    ``key`` is the dotted key (``"matcher.top_k"``) or ``None`` for a file-level error,
    ``value`` the offending value, ``allowed`` a human phrase for what would be accepted,
    ``origin`` the file path or ``"command line"`` where the value came from.
    """

    exit_code = EX_CONFIG

    def __init__(
        self,
        message: str,
        *,
        key: str | None = None,
        value: object = None,
        allowed: str | None = None,
        origin: str | None = None,
    ) -> None:
        super().__init__(_cap(message, MAX_MESSAGE))
        self.key = key
        self.value = value
        self.allowed = allowed
        self.origin = origin

    @classmethod
    def bad_value(cls, key: str, value: object, allowed: str, origin: str | None = None) -> ConfigError:
        msg = f"config key {_cap(key, MAX_SHOWN)!r} = {show_value(value)}: {allowed}" + _where(origin)
        return cls(msg, key=key, value=value, allowed=allowed, origin=origin)


def _where(origin: str | None) -> str:
    if not origin:
        return ""
    if origin == "command line":
        return " (from the command line)"
    return f" (in {_cap(origin, 300)})"


MAX_MESSAGE = 1000
"""The longest configuration error message; a value or key echoed in one is at most
:data:`MAX_SHOWN` characters, so a 1 MB value cannot make a 1 MB error."""
MAX_SHOWN = 120
MAX_CONFIG_BYTES = 1 << 20
"""A configuration file is a few kB; reading stops (and refuses) past this."""
MAX_KEY_DEPTH = 16
"""The schema nests three deep; tomllib takes quadratic time in a key's depth, so a file
with a key of more parts than this is refused before it is parsed."""
_DEEP_KEY_RE = re.compile(
    # linear: a bare key part is only tried where a word starts, and taken whole
    r"""(?:(?:(?<![A-Za-z0-9_-])[A-Za-z0-9_-]++|"[^"\n]*+"|'[^'\n]*+')[ \t]*+\.[ \t]*+){%d,}""" % MAX_KEY_DEPTH
)


def _cap(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


def show_value(value: object, limit: int = MAX_SHOWN) -> str:
    """Render a value the way it would be written in TOML, for error messages (at most
    ``limit`` characters: long values are cut, with "…")."""
    return _cap(_show(value, limit + 1, 0), limit)


def _show(value: object, budget: int, depth: int) -> str:
    # renders no more than about ``budget`` characters, however large or deep ``value`` is
    if depth > 8:
        return "…"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        v = value[:budget]
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + ('"' if len(v) == len(value) else "…")
    if isinstance(value, int):
        if value.bit_length() > 4 * budget:  # str() of a huge int is slow and long
            return f"<an integer of {value.bit_length()} bits>"
        return _cap(str(value), budget)
    if isinstance(value, (list, tuple, dict)):
        items = list(value.items()) if isinstance(value, dict) else list(value)
        parts, used = [], 2
        for item in items:
            if used >= budget:
                parts.append("…")
                break
            s = (f"{_cap(str(item[0]), budget)} = {_show(item[1], budget - used, depth + 1)}"
                 if isinstance(value, dict) else _show(item, budget - used, depth + 1))
            parts.append(s)
            used += len(s) + 2
        o, c = ("{", "}") if isinstance(value, dict) else ("[", "]")
        return o + ", ".join(parts) + c
    return _cap(repr(value), budget)


# --- constraints ---------------------------------------------------------------------
# A constraint is a function (value) -> None | str: None when fine, else the "allowed"
# phrase. Types are checked before constraints, from the field annotation.

Check = Callable[[Any], "str | None"]


def _choice(*options: str) -> Check:
    phrase = "must be one of " + ", ".join(show_value(o) for o in options)

    def check(v: str) -> str | None:
        if v in options:
            return None
        if len(v) > 80:
            return phrase
        close = difflib.get_close_matches(v, options, n=1)
        return phrase + (f" (did you mean {show_value(close[0])}?)" if close else "")

    return check


def _int_range(lo: int, hi: int | None = None) -> Check:
    phrase = f"must be an integer from {lo} to {hi}" if hi is not None else f"must be an integer >= {lo}"
    return lambda v: None if v >= lo and (hi is None or v <= hi) else phrase


def _positive(v: float) -> str | None:
    return None if math.isfinite(v) and v > 0 else "must be a number > 0"


def _share(v: float) -> str | None:
    return None if math.isfinite(v) and 0 < v <= 1 else "must be a number > 0 and <= 1"


def _non_negative(v: float) -> str | None:
    return None if math.isfinite(v) and v >= 0 else "must be a number >= 0"


def _endpoints(v: tuple[str, ...]) -> str | None:
    for ep in v:
        problem = endpoint_problem(ep)
        if problem:
            return f"{show_value(ep)} {problem}"
    return None


def endpoint_problem(ep: str) -> str | None:
    """Why ``ep`` is not a zenoh endpoint we accept (``proto/HOST:PORT``), or None."""
    m = _ENDPOINT_RE.match(ep)
    if not m:
        return "is not an endpoint of the form tcp/HOST:PORT (or udp/, tls/, quic/; IPv6 as [addr])"
    port = int(m.group("port"))
    if not 1 <= port <= 65535:
        return f"has port {port}: must be from 1 to 65535"
    return None


def _robot_id(v: str) -> str | None:
    if not _ROBOT_ID_RE.match(v):
        return "must be 1 to 64 characters from A-Z a-z 0-9 _ - (it is a zenoh key chunk)"
    if v in RESERVED_ROBOT_IDS:
        return f"is reserved ({show_value(v)} means every robot in 'lensd watch')"
    return None


def robot_id_problem(v: str) -> str | None:
    """Why ``v`` is not an acceptable robot id, or None."""
    return _robot_id(v)


def _key_prefix(v: str) -> str | None:
    chunks = v.split("/")
    if not v or not all(_PREFIX_CHUNK_RE.match(c) for c in chunks):
        return "must be zenoh key chunks of A-Z a-z 0-9 _ . - joined by '/', no wildcards, no leading or trailing '/'"
    return None


def _c(check: Check | None = None, example: bool = False) -> dict[str, Any]:
    """Field metadata: the constraint, and whether the example file may differ."""
    return {"check": check, "example": example}


def sanitise_robot_id(name: str) -> str:
    """Make a hostname into a robot id: runs of other characters become '-'."""
    rid = re.sub(r"[^A-Za-z0-9_-]+", "-", name.split(".")[0]).strip("-")[:64]
    if not rid:
        return "lensd"
    if rid in RESERVED_ROBOT_IDS:
        return "lensd-" + rid
    return rid


def default_robot_id() -> str:
    """The short hostname, sanitised; robots are usually named after their host."""
    return sanitise_robot_id(socket.gethostname())


# --- the schema ----------------------------------------------------------------------


@dataclass(frozen=True)
class SimConfig:
    """The simulated device: where its events come from and how fast they are replayed."""

    source: str = field(default="synthetic", metadata=_c(_choice("synthetic", "events", "frames")))
    path: str = field(default="", metadata=_c())
    speed: float = field(default=1.0, metadata=_c(_positive))
    loop: bool = field(default=False, metadata=_c())
    seed: int = field(default=0, metadata=_c(_int_range(0)))
    power_trace: str = field(default="", metadata=_c())


def _usb_address(v: str) -> str | None:
    if v == "" or re.fullmatch(r"[0-9]{1,3}:[0-9]{1,3}", v):
        return None
    return 'must be "" (any) or "BUS:ADDRESS" as lensd devices prints it, e.g. "4:55"'


def _usb_ids(v: tuple[str, ...]) -> str | None:
    from lensd.core.usbids import parse_id

    if v and all(parse_id(x) for x in v):
        return None
    return 'must be a non-empty list of USB ids, a vendor ("337d": any product) or vendor:product ("04b4:00f3")'


@dataclass(frozen=True)
class SpeckConfig:
    """The real Speck2f devkit on USB, through samna."""

    # which devkit: the index among Speck2f devkits sorted by USB address, or BUS:ADDRESS
    # (recorded samna serial numbers are empty, so they cannot tell boards apart)
    index: int = field(default=0, metadata=_c(_int_range(0, 63)))
    usb: str = field(default="", metadata=_c(_usb_address))
    # the devkits looked for: lensd.core.usbids.DEVKIT_USB_IDS, the list the udev rule grants
    vendor_ids: tuple[str, ...] = field(default=("337d", "04b4:00f3"), metadata=_c(_usb_ids))
    power_monitor: bool = field(default=True, metadata=_c())
    power_rate_hz: float = field(default=20.0, metadata=_c(_positive))
    latency_ms: float = field(default=100.0, metadata=_c(_non_negative))
    presence_poll_s: float = field(default=1.0, metadata=_c(_positive))


@dataclass(frozen=True)
class DeviceConfig:
    backend: str = field(default="auto", metadata=_c(_choice("auto", "sim", "speck")))
    sim: SimConfig = field(default_factory=SimConfig)
    speck: SpeckConfig = field(default_factory=SpeckConfig)


@dataclass(frozen=True)
class MapConfig:
    dir: str = field(default="/var/lib/lensd/maps", metadata=_c())
    file: str = field(default="", metadata=_c())
    demo_if_empty: bool = field(default=True, metadata=_c())
    poll_s: float = field(default=1.0, metadata=_c(_positive))
    allow_remote_load: bool = field(default=False, metadata=_c())
    max_bytes: int = field(default=64 * 1024 * 1024, metadata=_c(_int_range(1)))
    # teach and repeat (map/teach): off by default, like map/load
    allow_teach: bool = field(default=False, metadata=_c())
    teach_dir: str = field(default="/var/lib/lensd/teach", metadata=_c())
    teach_max_s: float = field(default=3600.0, metadata=_c(_positive))


@dataclass(frozen=True)
class AtlasConfig:
    """Atlases (routes as segment maps); see config/lensd.toml for what each key means."""

    history_bins: int = field(default=0, metadata=_c(_int_range(0, 600)))
    warm_swaps: bool = field(default=True, metadata=_c())
    relocalise: bool = field(default=True, metadata=_c())
    relocalise_after_s: float = field(default=10.0, metadata=_c(_positive))
    verify: bool = field(default=True, metadata=_c())
    verify_cpu_share: float = field(default=0.1, metadata=_c(_share))
    cpu_budget_s: float = field(default=5.0, metadata=_c(_positive))


@dataclass(frozen=True)
class MatcherConfig:
    sequence_length: int = field(default=0, metadata=_c(_int_range(0)))
    min_spikes: int = field(default=1, metadata=_c(_int_range(0)))
    top_k: int = field(default=5, metadata=_c(_int_range(1, 50)))
    bin_s: float = field(default=1.0, metadata=_c(_positive))
    # "auto": the map's own choice (template maps: paced; the paper's STDP maps: diagonal)
    kind: str = field(default="auto", metadata=_c(_choice("auto", "diagonal", "flexible", "paced")))


@dataclass(frozen=True)
class TrackConfig:
    """The pose track (lensd.track); see config/lensd.toml for what each key means."""

    enabled: bool = field(default=False, metadata=_c())
    process_noise: float = field(default=0.5, metadata=_c(_positive))
    measurement_noise: float = field(default=0.0, metadata=_c(_non_negative))
    lost_after_s: float = field(default=5.0, metadata=_c(_positive))
    gate_sigma: float = field(default=3.0, metadata=_c(_positive))
    init_bins: int = field(default=3, metadata=_c(_int_range(1, 100)))
    max_speed: float = field(default=4.0, metadata=_c(_positive))


def _path(v: str) -> str | None:
    if v and not os.path.isabs(os.path.expanduser(v)):
        return "must be an absolute path (or start with ~), or empty"
    return None


def _names(v: tuple[str, ...]) -> str | None:
    for name in v:
        if not name or name != name.strip() or ":" in name:
            return f"{show_value(name)} must be a non-empty name without ':' or surrounding spaces"
    return None


@dataclass(frozen=True)
class TlsConfig:
    """zenoh's TLS for ``tls/`` endpoints (``transport/link/tls``): PEM file paths.

    A listener needs ``listen_certificate`` + ``listen_private_key``; with
    ``enable_mtls`` it also demands a client certificate signed by
    ``root_ca_certificate``, and a certificate's common name is what
    ``zenoh.access.map_loader_certs`` names. A connecting side checks the other
    end against ``root_ca_certificate`` and, for mutual TLS, presents
    ``connect_certificate`` + ``connect_private_key``.
    """

    root_ca_certificate: str = field(default="", metadata=_c(_path))
    listen_certificate: str = field(default="", metadata=_c(_path))
    listen_private_key: str = field(default="", metadata=_c(_path))
    connect_certificate: str = field(default="", metadata=_c(_path))
    connect_private_key: str = field(default="", metadata=_c(_path))
    enable_mtls: bool = field(default=False, metadata=_c())
    verify_name_on_connect: bool = field(default=True, metadata=_c())

    def files(self) -> dict[str, str]:
        """The configured file keys and their paths (empty ones left out)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), str) and getattr(self, f.name)}


@dataclass(frozen=True)
class AuthConfig:
    """zenoh's user/password authentication (``transport/auth/usrpwd``).

    ``user`` + ``password_file`` are what this session presents when it connects
    (the password is read from the file, so no secret sits in lensd.toml);
    ``dictionary_file`` (lines ``user:password``) is what a listener accepts:
    with it set, a session that presents no valid pair cannot connect.
    """

    user: str = field(default="", metadata=_c())
    password_file: str = field(default="", metadata=_c(_path))
    dictionary_file: str = field(default="", metadata=_c(_path))


@dataclass(frozen=True)
class AccessConfig:
    """zenoh's access control on this session (``access_control``).

    With ``enabled`` and no ``file``, lensd writes the rules itself (see
    :func:`lensd.bus.session.access_control`): everyone it lets connect may subscribe and
    query this robot's keys, only the users in ``map_loaders`` (zenoh usernames,
    needs ``zenoh.auth.dictionary_file``) or certificates in ``map_loader_certs``
    (common names, needs mutual TLS) may query ``map/load``, and nobody but this
    daemon may publish, answer queries or declare liveliness under its keys.
    ``file`` is a JSON5 file holding a zenoh ``access_control`` object used as it
    is instead, for rules of your own.
    """

    enabled: bool = field(default=False, metadata=_c())
    map_loaders: tuple[str, ...] = field(default=(), metadata=_c(_names))
    map_loader_certs: tuple[str, ...] = field(default=(), metadata=_c(_names))
    file: str = field(default="", metadata=_c(_path))


@dataclass(frozen=True)
class ZenohConfig:
    """How the daemon joins the zenoh network. See config/lensd.toml for the why of the defaults."""

    mode: str = field(default="peer", metadata=_c(_choice("peer", "client", "router")))
    listen: tuple[str, ...] = field(default=(DEFAULT_LISTEN,), metadata=_c(_endpoints))
    connect: tuple[str, ...] = field(default=(), metadata=_c(_endpoints))
    scouting: bool = field(default=False, metadata=_c())
    gossip: bool = field(default=True, metadata=_c())
    key_prefix: str = field(default="lensd", metadata=_c(_key_prefix))
    status_period_s: float = field(default=5.0, metadata=_c(_positive))
    tls: TlsConfig = field(default_factory=TlsConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    access: AccessConfig = field(default_factory=AccessConfig)


@dataclass(frozen=True)
class LogConfig:
    level: str = field(default="info", metadata=_c(_choice("debug", "info", "warning", "error", "critical")))
    format: str = field(default="auto", metadata=_c(_choice("auto", "json", "console")))


@dataclass(frozen=True)
class PowerConfig:
    period_s: float = field(default=1.0, metadata=_c(_positive))
    host: str = field(default="auto", metadata=_c(_choice("auto", "off")))
    host_root: str = field(default="/sys")


def _ros_namespace(v: str) -> str | None:
    from lensd.ros.formats import namespace_problem

    return namespace_problem(v)


def _ros_topic(v: str) -> str | None:
    from lensd.ros.formats import topic_problem

    return topic_problem(v)


def _ros_topic_or_off(v: str) -> str | None:
    return None if v == "" else _ros_topic(v)


def _ros_node(v: str) -> str | None:
    from lensd.ros.formats import node_problem

    return node_problem(v)


def _ros_frame(v: str) -> str | None:
    ok = re.fullmatch(r"[A-Za-z0-9_.-][A-Za-z0-9_/.-]{0,127}", v)
    return None if ok else "must be 1 to 128 characters from A-Z a-z 0-9 _ / . -, not starting with '/' (a tf2 frame id)"


@dataclass(frozen=True)
class RosConfig:
    """ROS 2 output over the same zenoh session (lensd.ros; needs the ``lensd[ros]`` extra)."""

    enabled: bool = field(default=False, metadata=_c())
    flavour: str = field(default="rmw_zenoh", metadata=_c(_choice("rmw_zenoh", "bridge")))
    distro: str = field(default="jazzy", metadata=_c(_choice("humble", "jazzy", "kilted")))
    domain_id: int = field(default=-1, metadata=_c(_int_range(-1, 232)))
    namespace: str = field(default="", metadata=_c(_ros_namespace))
    node_name: str = field(default="lensd", metadata=_c(_ros_node))
    topic: str = field(default="lensd/pose", metadata=_c(_ros_topic))
    diagnostics_topic: str = field(default="/diagnostics", metadata=_c(_ros_topic))
    frame_id: str = field(default="map", metadata=_c(_ros_frame))
    place_topic: str = field(default="lensd/place", metadata=_c(_ros_topic_or_off))
    initialpose_topic: str = field(default="initialpose", metadata=_c(_ros_topic_or_off))
    initialpose_max_m: float = field(default=10.0, metadata=_c(_positive))


@dataclass(frozen=True)
class RecordingConfig:
    """Event recordings (``lensd record`` and the daemon's teach)."""

    min_free_mb: float = field(default=500.0, metadata=_c(_non_negative))
    progress_period_s: float = field(default=1.0, metadata=_c(_positive))


@dataclass(frozen=True)
class Config:
    """The whole configuration. ``Config()`` alone is a valid one, save for robot_id."""

    robot_id: str = field(default="lensd", metadata=_c(_robot_id, example=True))
    device: DeviceConfig = field(default_factory=DeviceConfig)
    map: MapConfig = field(default_factory=MapConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    atlas: AtlasConfig = field(default_factory=AtlasConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    log: LogConfig = field(default_factory=LogConfig)
    power: PowerConfig = field(default_factory=PowerConfig)
    ros: RosConfig = field(default_factory=RosConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)

    def as_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples as lists), e.g. for ``lensd config --dump``."""
        return _as_dict(self)


def _as_dict(obj: Any) -> Any:
    if is_dataclass(obj):
        return {f.name: _as_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, tuple):
        return [_as_dict(v) for v in obj]
    return obj


# --- loading -------------------------------------------------------------------------


def all_keys(cls: type = Config, prefix: str = "") -> list[str]:
    """Every dotted leaf key of the schema, in declaration order."""
    out: list[str] = []
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        t = hints[f.name]
        if isinstance(t, type) and is_dataclass(t):
            out.extend(all_keys(t, prefix + f.name + "."))
        else:
            out.append(prefix + f.name)
    return out


def example_keys() -> set[str]:
    """Keys whose value in config/lensd.toml is an example, not the default."""
    return {k for k in all_keys() if _field_for(k).metadata.get("example")}


def _field_for(key: str) -> Any:
    cls: Any = Config
    parts = key.split(".")
    for i, part in enumerate(parts):
        f = {f.name: f for f in fields(cls)}[part]
        if i == len(parts) - 1:
            return f
        cls = typing.get_type_hints(cls)[part]
    raise KeyError(key)  # pragma: no cover


def _suggest(key: str) -> str:
    if len(key) > 80:
        return ""
    close = difflib.get_close_matches(key, all_keys() + _section_keys(), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _section_keys(cls: type = Config, prefix: str = "") -> list[str]:
    out: list[str] = []
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        if is_dataclass(hints[f.name]):
            out.append(prefix + f.name)
            out.extend(_section_keys(hints[f.name], prefix + f.name + "."))
    return out


def _type_name(t: Any) -> str:
    if t is bool:
        return "a boolean (true or false)"
    if t is int:
        return "an integer"
    if t is float:
        return "a number"
    if t is str:
        return "a string"
    return "a list of strings"


def _coerce(key: str, t: Any, value: object, origin: str) -> object:
    """Check the TOML type strictly; the only conversions are int -> float and list -> tuple."""
    ok: bool
    if t is bool:
        ok = isinstance(value, bool)
    elif t is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif t is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            try:
                value = float(value)  # type: ignore[arg-type]
            except OverflowError:
                raise ConfigError.bad_value(key, value, "must be a number within the float range", origin) from None
    elif t is str:
        ok = isinstance(value, str)
    else:  # tuple[str, ...]
        ok = isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
        if ok:
            value = tuple(value)  # type: ignore[arg-type]
    if not ok:
        raise ConfigError.bad_value(key, value, "must be " + _type_name(t), origin)
    for text in (value,) if isinstance(value, str) else value if isinstance(value, tuple) else ():
        if not is_utf8(text):  # e.g. a lone surrogate from a command line of non-UTF-8 bytes
            raise ConfigError.bad_value(key, value, "must be valid UTF-8 text (it holds a lone surrogate)", origin)
    return value



def _build(cls: Any, table: Mapping[str, Any], prefix: str, origins: Mapping[str, str]) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name: f for f in fields(cls)}
    for k in table:
        if k not in names:
            key = _cap(prefix + k, MAX_SHOWN)
            where = origins.get(key) or next(
                (o for ok, o in origins.items() if ok.startswith(key + ".")), origins.get("", "")
            )
            msg = f"config key {key!r} is unknown{_suggest(key)}" + _where(where)
            raise ConfigError(msg, key=key, value=table[k], allowed="a known key", origin=where or None)
    kwargs: dict[str, Any] = {}
    for name, f in names.items():
        key = prefix + name
        t = hints[name]
        if is_dataclass(t):
            sub = table.get(name, {})
            if not isinstance(sub, Mapping):
                raise ConfigError.bad_value(key, sub, "must be a table (a [section])", origins.get(key))
            kwargs[name] = _build(t, sub, key + ".", origins)
        elif name in table:
            origin = origins.get(key, "")
            value = _coerce(key, t, table[name], origin)
            check = f.metadata.get("check")
            problem = check(value) if check else None
            if problem:
                raise ConfigError.bad_value(key, value, problem, origin or None)
            kwargs[name] = value
        elif name == "robot_id" and prefix == "":
            kwargs[name] = default_robot_id()
    return cls(**kwargs)


def _cross_check(cfg: Config, origins: Mapping[str, str]) -> None:
    """Rules that involve more than one key."""
    sim = cfg.device.sim
    if cfg.device.backend != "speck" and sim.source in ("events", "frames") and not sim.path:
        raise ConfigError.bad_value(
            "device.sim.path", sim.path,
            f"required when device.sim.source = {show_value(sim.source)}",
            origins.get("device.sim.path") or origins.get("device.sim.source"),
        )
    z = cfg.zenoh
    if z.mode == "client" and not z.connect and not z.scouting:
        raise ConfigError.bad_value(
            "zenoh.connect", list(z.connect),
            "a client needs at least one endpoint to connect to (or zenoh.scouting = true)",
            origins.get("zenoh.connect") or origins.get("zenoh.mode"),
        )
    _cross_check_security(z, origins)


def _cross_check_security(z: ZenohConfig, origins: Mapping[str, str]) -> None:
    """TLS, user/password and access-control keys that only make sense together,
    and the files they name (readable by the user lensd runs as)."""

    def where(key: str) -> str | None:
        return origins.get("zenoh." + key) or origins.get("")

    def need(key: str, value: object, why: str, blame: str) -> None:
        raise ConfigError.bad_value("zenoh." + key, value, why, where(blame) or where(key))

    t, a, acl = z.tls, z.auth, z.access
    if z.mode != "client" and any(ep.startswith(_TLS_PROTOS) for ep in z.listen):
        for k in ("listen_certificate", "listen_private_key"):
            if not getattr(t, k):
                need(f"tls.{k}", "", "required to listen on a tls/ endpoint", "listen")
    for side in ("listen", "connect"):
        cert, key = getattr(t, f"{side}_certificate"), getattr(t, f"{side}_private_key")
        if bool(cert) != bool(key):
            missing = f"tls.{side}_private_key" if cert else f"tls.{side}_certificate"
            need(missing, "", f"tls.{side}_certificate and tls.{side}_private_key go together", missing)
    if t.enable_mtls and any(ep.startswith("tls/") for ep in z.connect) and not t.connect_certificate:
        need("tls.connect_certificate", "", "required with tls.enable_mtls = true and a tls/ endpoint in zenoh.connect "
             "(mutual TLS: this side shows its certificate too)", "tls.enable_mtls")
    if t.enable_mtls and not t.root_ca_certificate:
        need("tls.root_ca_certificate", "", "required with tls.enable_mtls = true (it signs the peers' certificates)", "tls.enable_mtls")
    if bool(a.user) != bool(a.password_file):
        missing = "auth.password_file" if a.user else "auth.user"
        need(missing, "", "auth.user and auth.password_file go together", missing)
    if acl.map_loaders and not a.dictionary_file:
        need("access.map_loaders", list(acl.map_loaders),
             "names zenoh users, so this robot must check them: set zenoh.auth.dictionary_file", "access.map_loaders")
    if acl.map_loader_certs and not t.enable_mtls:
        need("access.map_loader_certs", list(acl.map_loader_certs),
             "names client certificates, which only mutual TLS checks: set zenoh.tls.enable_mtls = true", "access.map_loader_certs")
    if acl.file and (acl.map_loaders or acl.map_loader_certs):
        need("access.file", acl.file, "replaces the generated rules: put the map loaders in that file instead of access.map_loaders/map_loader_certs", "access.file")
    if (acl.map_loaders or acl.map_loader_certs or acl.file) and not acl.enabled:
        need("access.enabled", False, "must be true for access.map_loaders, map_loader_certs or file to take effect", "access.enabled")
    files = {f"tls.{k}": v for k, v in t.files().items()}
    files.update({f"auth.{k}": getattr(a, k) for k in ("password_file", "dictionary_file") if getattr(a, k)})
    if acl.file:
        files["access.file"] = acl.file
    for key, path in files.items():
        problem = file_problem(path) or content_problem(key, path)
        if problem:
            need(key, path, problem, key)
    for side in ("listen", "connect"):
        problem = _pair_problem(getattr(t, f"{side}_certificate"), getattr(t, f"{side}_private_key"))
        if problem:
            need(f"tls.{side}_private_key", getattr(t, f"{side}_private_key"), problem, f"tls.{side}_private_key")
    if acl.enabled and acl.file:
        problem = _acl_problem(acl.file)
        if problem:
            need("access.file", acl.file, problem, "access.file")
    listens_tls = z.mode != "client" and any(ep.startswith(_TLS_PROTOS) for ep in z.listen)
    if t.enable_mtls and z.mode != "client" and z.listen and not all(ep.startswith(_TLS_PROTOS) for ep in z.listen):
        plain = next(ep for ep in z.listen if not ep.startswith(_TLS_PROTOS))
        need("listen", list(z.listen), f"has {plain!r}, which is not TLS: with tls.enable_mtls = true a peer without a "
             "certificate could connect there; listen on tls/ endpoints only", "listen")
    if t.enable_mtls and not listens_tls and not any(ep.startswith(_TLS_PROTOS) for ep in z.connect):
        need("tls.enable_mtls", True, "no tls/ endpoint in zenoh.listen or zenoh.connect, so mutual TLS would check nobody",
             "tls.enable_mtls")


_TLS_PROTOS = ("tls/", "quic/")
_PEM_CERT_RE = re.compile(rb"-----BEGIN CERTIFICATE-----\s*[A-Za-z0-9+/=\s]+-----END CERTIFICATE-----")
_PEM_KEY_RE = re.compile(rb"-----BEGIN ((?:RSA |EC |ENCRYPTED )?PRIVATE KEY)-----\s*[A-Za-z0-9+/=\s]+-----END \1-----")
MAX_SECRET_BYTES = 1 << 20
"""A certificate, key, password, dictionary or access-control file is a few kB."""


def _read_limited(path: str) -> bytes:
    with open(Path(path).expanduser(), "rb") as f:
        return f.read(MAX_SECRET_BYTES + 1)


def read_password(path: str) -> str | None:
    """The password in ``path`` (its first line, stripped), or None if there is none."""
    try:
        lines = _read_limited(path).decode("utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return None
    return (lines[0].strip() if lines else "") or None


def content_problem(key: str, path: str) -> str | None:
    """Why the security file at ``path`` (for zenoh key ``key``) would not protect what the
    configuration says it protects, or None. A file zenoh would take as "no setting"
    (an empty dictionary, a certificate with no certificate in it) is refused here."""
    try:
        raw = _read_limited(path)
    except OSError as exc:
        return f"cannot be read by uid {os.getuid()}: {exc.strerror or exc}"
    if len(raw) > MAX_SECRET_BYTES:
        return f"is over {MAX_SECRET_BYTES} bytes"
    name = key.rsplit(".", 1)[-1]
    if key.startswith("tls."):
        if name.endswith("private_key"):
            if not _PEM_KEY_RE.search(raw):
                return "holds no PEM private key (-----BEGIN PRIVATE KEY-----)"
            if b"ENCRYPTED PRIVATE KEY" in raw:
                return "is an encrypted private key, which zenoh cannot use"
        elif not _PEM_CERT_RE.search(raw):
            return "holds no PEM certificate (-----BEGIN CERTIFICATE-----)"
        return None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        return f"is not UTF-8 text ({exc.reason} at byte {exc.start})"
    if name == "password_file":
        lines = text.splitlines()
        if not (lines and lines[0].strip()):
            return "is empty: its first line is the password"
    elif name == "dictionary_file":
        entries = [ln for ln in text.splitlines() if ln.strip()]
        if not entries:
            return "has no user:password lines, so zenoh would turn authentication off"
        for i, ln in enumerate(text.splitlines(), 1):
            if ln.strip() and not re.fullmatch(r"[^:\s]+:\S+", ln.strip()):
                return f"line {i} is not user:password (a non-empty user without ':' and a non-empty password)"
    return None


def _pair_problem(cert: str, key: str) -> str | None:
    """Whether private key ``key`` belongs to certificate ``cert`` (needs the optional
    ``cryptography`` package; without it zenoh's own check at start is what refuses)."""
    if not (cert and key):
        return None
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
    except ImportError:
        return None
    try:
        c = x509.load_pem_x509_certificate(_read_limited(cert))
    except (OSError, ValueError) as exc:
        return f"its certificate cannot be parsed: {_cap(str(exc), 200)}"
    try:
        k = serialization.load_pem_private_key(_read_limited(key), password=None)
    except (OSError, ValueError, TypeError) as exc:
        return f"cannot be parsed: {_cap(str(exc), 200)}"
    der = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if c.public_key().public_bytes(*der) != k.public_key().public_bytes(*der):
        return f"does not belong to the certificate {cert!r} (the public keys differ)"
    return None


def _acl_problem(path: str) -> str | None:
    """Why zenoh would not take the access-control JSON5 in ``path``, or None."""
    try:
        text = _read_limited(path).decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        return f"cannot be read as UTF-8 text: {getattr(exc, 'strerror', None) or exc}"
    if not text.strip():
        return "is empty: it must hold a zenoh access_control object"
    try:
        import zenoh
    except ImportError:  # pragma: no cover - zenoh is a dependency
        return None
    try:
        zenoh.Config().insert_json5("access_control", text)
    except Exception as exc:  # zenoh.ZError; the message is zenoh's JSON5 reason
        return "is not a zenoh access_control object: " + clean_zenoh_reason(str(exc))
    return None


_ZENOH_AT_RE = re.compile(r"\s+at\s+/\S+?\.rs:\d+\.?")
_JSON5_MSG_RE = re.compile(r'Json5Err\(Message \{ msg: "(?P<msg>(?:[^"\\]|\\.)*)"(?:, location: Some\(Location \{ line: (?P<line>\d+), column: (?P<col>\d+) \}\))?.*', re.S)


def clean_zenoh_reason(text: str) -> str:
    """zenoh's error text without the build paths of zenoh's own source
    (`` at /root/.cargo/.../x.rs:123.``) and without Rust's debug wrapping, on one line."""
    text = _ZENOH_AT_RE.sub("", text).strip()
    m = _JSON5_MSG_RE.search(text)
    if m:
        msg = m.group("msg").encode().decode("unicode_escape", "replace")
        msg = msg.strip().splitlines()[-1].lstrip(" =") if "-->" in msg else msg
        where = f" (line {m.group('line')}, column {m.group('col')})" if m.group("line") else ""
        text = text[: m.start()] + msg + where
    return _cap(" ".join(text.split()).rstrip(" ."), 300)


def file_problem(path: str) -> str | None:
    """Why the file at ``path`` (``~`` expanded) cannot be read by this process, or None."""
    p = Path(path).expanduser()
    try:
        if not p.is_file():
            return "does not exist" if not p.exists() else "is not a file"
        with open(p, "rb"):
            pass
    except OSError as exc:
        return f"cannot be read by uid {os.getuid()}: {exc.strerror or exc}"
    return None


def _set_dotted(table: dict[str, Any], key: str, value: object) -> None:
    parts = key.split(".")
    node = table
    for i, part in enumerate(parts[:-1]):
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError.bad_value(".".join(parts[: i + 1]), nxt, "must be a table (a [section])", "command line")
        node = nxt
    node[parts[-1]] = value


def load_config(path: str | Path | None = None, overrides: Mapping[str, object] | None = None) -> Config:
    """Read ``path`` (``None``: no file, all defaults) and apply dotted ``overrides``.

    Overrides come from the command line, already typed:
    ``{"robot_id": "r1", "zenoh.listen": ["tcp/127.0.0.1:7500"], "device.sim.speed": 10.0}``;
    they are checked exactly like file values. A path given but missing, unreadable or
    not valid TOML is a :class:`ConfigError` (the TOML error carries its line).
    """
    table: dict[str, Any] = {}
    origins: dict[str, str] = {}
    if path is not None:
        p = Path(path)
        name = show_value(str(p))
        try:
            with open(p, "rb") as f:
                raw = f.read(MAX_CONFIG_BYTES + 1)
        except FileNotFoundError:
            raise ConfigError(f"config file {name} does not exist", origin=str(p)) from None
        except OSError as exc:
            raise ConfigError(f"config file {name} cannot be read: {exc.strerror or exc}", origin=str(p)) from None
        if len(raw) > MAX_CONFIG_BYTES:
            raise ConfigError(f"config file {name} is over {MAX_CONFIG_BYTES} bytes", origin=str(p))
        if _DEEP_KEY_RE.search(raw.decode("utf-8", "replace")):
            raise ConfigError(f"config file {name} has a key of more than {MAX_KEY_DEPTH} parts", origin=str(p))
        try:
            table = tomllib.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise ConfigError(f"config file {name} is not UTF-8: {exc.reason} at byte {exc.start}", origin=str(p)) from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {name} is not valid TOML: {_cap(str(exc), 300)}", origin=str(p)) from None
        except RecursionError:
            raise ConfigError(f"config file {name} is not valid TOML: nested too deeply", origin=str(p)) from None
        except (ValueError, OverflowError, MemoryError) as exc:  # e.g. an integer of 5000 digits
            raise ConfigError(f"config file {name} has an unreadable value: {_cap(str(exc), 200)}", origin=str(p)) from None
        origins[""] = str(p)
        for key in _leaf_keys(table):
            origins[key] = str(p)
    for key, value in (overrides or {}).items():
        _set_dotted(table, key, value)
        origins[key] = "command line"
    cfg = _build(Config, table, "", origins)
    _cross_check(cfg, origins)
    return cfg


def _leaf_keys(table: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Every dotted key of ``table`` (iterative: a hostile file may nest tables deeply)."""
    out: list[str] = []
    todo: list[tuple[Mapping[str, Any], str, int]] = [(table, prefix, 0)]
    while todo:
        t, pre, depth = todo.pop()
        for k, v in t.items():
            out.append(pre + k)
            if isinstance(v, Mapping) and depth < MAX_KEY_DEPTH:  # deeper is unknown anyway
                todo.append((v, pre + k + ".", depth + 1))
    return out


def parse_override(text: str) -> tuple[str, object]:
    """Parse a ``--set KEY=VALUE`` argument; VALUE is TOML (``10``, ``true``, ``["a"]``)
    and, when it is not valid TOML, a bare string (so ``--set robot_id=r1`` works)."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"override {show_value(text)} is not KEY=VALUE", origin="command line")
    try:
        parsed: object = tomllib.loads("v = " + value.strip())["v"]
    except (tomllib.TOMLDecodeError, RecursionError, ValueError, OverflowError, MemoryError, KeyError):
        parsed = value.strip()
    return key, parsed


def default_config_path() -> Path | None:
    """``$LENSD_CONFIG`` if set (an explicit request: it must exist), else
    /etc/lensd/lensd.toml if it exists, else None (run on defaults)."""
    env = os.environ.get("LENSD_CONFIG")
    if env:
        return Path(env)
    return DEFAULT_CONFIG_PATH if DEFAULT_CONFIG_PATH.exists() else None


def with_overrides(cfg: Config, overrides: Mapping[str, object]) -> Config:
    """A copy of ``cfg`` with dotted overrides applied (and checked)."""
    base = cfg.as_dict()
    for key, value in overrides.items():
        _set_dotted(base, key, value)
    origins = {k: "command line" for k in overrides}
    out = _build(Config, base, "", origins)
    _cross_check(out, origins)
    return out


def client_zenoh(
    base: ZenohConfig | None = None,
    connect: tuple[str, ...] | list[str] = (),
    *,
    scout: bool = False,
    prefix: str | None = None,
) -> ZenohConfig:
    """The session a client of the robots opens (``lensd watch``, ``status``, ``map push``).

    ``base`` is the ``[zenoh]`` section of a configuration file (``--config``), or
    None for none. The client keeps its connecting side -- ``tls`` (CA, client
    certificate, mutual TLS, name check) and ``auth`` (user, password file) -- and
    its ``key_prefix``; it never listens and enforces no access rules (that is the
    robot's and the router's job). It connects to ``connect`` if given, else to the
    file's ``zenoh.connect``, else to the local daemon (:data:`DEFAULT_LISTEN`);
    ``scout`` makes it a non-listening peer that finds robots by multicast instead.
    Endpoints are checked like the file's (:class:`ConfigError`).
    """
    b = base or ZenohConfig()
    eps = tuple(connect) or b.connect
    for ep in eps:
        problem = endpoint_problem(ep)
        if problem:
            raise ConfigError(f"--connect {ep!r} {problem}", key="--connect", value=ep)
    pre = b.key_prefix if prefix is None else prefix
    problem = _key_prefix(pre)
    if problem:
        raise ConfigError(f"--prefix {pre!r} {problem}", key="--prefix", value=pre)
    tls = TlsConfig(
        root_ca_certificate=b.tls.root_ca_certificate,
        connect_certificate=b.tls.connect_certificate,
        connect_private_key=b.tls.connect_private_key,
        enable_mtls=b.tls.enable_mtls,
        verify_name_on_connect=b.tls.verify_name_on_connect,
    )
    auth = AuthConfig(user=b.auth.user, password_file=b.auth.password_file)
    if scout:
        return ZenohConfig(mode="peer", listen=(), connect=eps, scouting=True, key_prefix=pre, tls=tls, auth=auth)
    return ZenohConfig(mode="client", listen=(), connect=eps or (DEFAULT_LISTEN,), scouting=False, gossip=False,
                       key_prefix=pre, tls=tls, auth=auth)


def client_zenoh_from_file(path: str | Path | None, connect: tuple[str, ...] | list[str] = (), *,
                           scout: bool = False, prefix: str | None = None) -> ZenohConfig:
    """:func:`client_zenoh` on the ``[zenoh]`` section of the file at ``path`` (None: no file)."""
    base = load_config(path).zenoh if path is not None else None
    return client_zenoh(base, connect, scout=scout, prefix=prefix)
