"""The zenoh adapter: one session, lensd's keys, and guards against zenoh-python's traps.

Everything the daemon and the clients do on the network goes through :class:`Bus`. It
exists less to shorten calls than to make five zenoh-python 1.x behaviours harmless;
each was reproduced on eclipse-zenoh 1.10.2 before being designed around:

1. **An unclosed session hangs the interpreter at exit.** A plain Python function
   given as a subscriber or queryable handler runs on a non-daemon Python thread
   ("pyo3-closure") that lives until the entity is undeclared. Python joins
   non-daemon threads *before* ``atexit`` handlers run, so ``atexit.register(
   session.close)`` never gets its turn: the process hangs forever. Bus registers no
   Python-thread handlers at all (see 2), closes in ``__exit__`` and in
   :meth:`Bus.close` (idempotent), and as a backstop registers its close with
   ``threading._register_atexit``, which runs before non-daemon threads are joined
   (plain ``atexit`` where that private hook is missing).

2. **An undrained FIFO channel stalls the whole session.** With the default handler
   (a FIFO channel of 256) nobody reading one subscriber blocks the session's receive
   path: every other subscriber and query reply on that session stops, and a
   publisher in the same session blocks in ``put``. Bus hands zenoh only tiny
   ``Callback(..., indirect=False)`` handlers that copy the sample and append it to a
   bounded deque that drops the *oldest* entry when full (counted as ``dropped``); a
   daemon thread per subscription/queryable drains it and calls the user's function.
   A slow consumer loses old samples, never stalls the network.

3. **Exceptions in callbacks vanish from view.** zenoh-python catches them and logs
   "callback error" on the stdlib logger ``zenoh.handlers`` (stderr by default, not
   our log stream, not counted), and a query whose handler raised simply gets no
   reply: the querier sees silence, not an error. Bus calls every user function
   inside a guard that logs with structlog, counts ``callback_errors``, and for a
   queryable replies with a ``lensd.error/1`` error reply.

4. **A peer with no listen setting listens on every interface, on a random port**
   (zenoh's default ``tcp/[::]:0``; a router: ``tcp/[::]:7447``). Bus always writes
   ``listen/endpoints`` explicitly: the configured list (default loopback, see
   lensd.config), and ``[]`` for clients, which would otherwise listen too if given one.

5. **zenoh's own logs go to stdout**, with ANSI colours even when stdout is not a
   terminal, but only once ``zenoh.init_log_from_env_or`` or
   ``zenoh.try_init_log_from_env`` has been called (without either, zenoh 1.10's
   Rust side logs nothing, whatever ``RUST_LOG`` says). Under systemd stdout is our
   JSON log stream, so lensd never calls them. To debug zenoh itself, run lensd in a
   terminal with ``LENSD_ZENOH_LOG=debug`` (a RUST_LOG-style filter; ``RUST_LOG``, if
   also set, wins): :meth:`Bus.open` then turns zenoh's logging on, knowing that its
   lines, on stdout, will be interleaved with ours.

Late joiners: each :meth:`Bus.publisher` also declares a queryable on its own key that
answers with the last message published, so ``get("lensd/*/place")`` returns every
robot's latest estimate at once. zenoh-ext's AdvancedPublisher cache was considered
and not used: it is marked unstable, it needs ``timestamping`` enabled, and its cache
answers only AdvancedSubscribers (a plain ``get`` on the key returns nothing), so a
third-party client in any other zenoh binding could not use it.
"""
from __future__ import annotations

import atexit
import collections
import json
import os
import threading
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Generic, Mapping, TypeVar

import structlog
import zenoh

from lensd.bus import protocol
from lensd.config import ConfigError, ZenohConfig, clean_zenoh_reason, content_problem, file_problem
from lensd.errors import UnavailableError, describe

_log = structlog.get_logger("lensd.bus")

T = TypeVar("T")

QueryHandler = Callable[[dict[str, str], "bytes | None"], "tuple[bytes, str] | None"]
"""handler(params, payload) -> (payload bytes, encoding string), or None for no reply."""


class BusError(UnavailableError):
    """The session could not be opened, or was used after close."""


class QueryError(Exception):
    """Raise from a queryable handler to refuse a query: the querier gets a
    ``lensd.error/1`` error reply with this ``reason`` (logged at info, no traceback).
    ``error`` is a short machine-readable kind: "rejected", "bad_request", "not_found"."""

    def __init__(self, reason: str, error: str = "rejected") -> None:
        super().__init__(reason)
        self.reason = reason
        self.error = error


@dataclass(frozen=True)
class Received:
    """One sample as a subscriber callback gets it: plain data, no zenoh objects."""

    key: str
    payload: bytes
    encoding: str
    kind: str  # "put" or "delete"

    def decode(self, expected_schema: str | None = None) -> dict[str, Any]:
        """The lensd message in it (raises :class:`lensd.bus.protocol.ProtocolError`)."""
        return protocol.decode(self.payload, expected_schema)


@dataclass(frozen=True)
class Reply:
    """One reply to :meth:`Bus.get`. ``key`` is None for an error reply."""

    ok: bool
    key: str | None
    payload: bytes
    encoding: str

    def decode(self, expected_schema: str | None = None) -> dict[str, Any]:
        """The lensd message in an ok reply (raises ProtocolError)."""
        return protocol.decode(self.payload, expected_schema)

    def error_reason(self) -> str:
        """For an error reply: the reason from its ``lensd.error/1`` body, or its text."""
        try:
            return str(protocol.decode(self.payload, protocol.SCHEMA_ERROR)["reason"])
        except protocol.ProtocolError:
            pass
        try:  # zenoh's own error replies are plain text
            text = self.payload.decode("utf-8")
        except UnicodeDecodeError:
            return f"an error reply lensd cannot read ({len(self.payload)} bytes, {self.encoding or 'no encoding'})"
        if not text.isprintable():
            return f"an error reply lensd cannot read ({len(self.payload)} bytes, {self.encoding or 'no encoding'})"
        return text[:500]


class Stats:
    """Counters shared by everything on one Bus (reported in lensd.status/1 ``bus``)."""

    NAMES = ("published", "publish_errors", "received", "dropped", "callback_errors", "queries", "query_errors")

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c = dict.fromkeys(self.NAMES, 0)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


def _zcallback(fn: Callable[[Any], None]) -> Any:
    """A zenoh handler that runs ``fn`` on zenoh's own thread (no Python thread, see
    pitfall 1). ``fn`` must be quick and must not raise."""
    try:
        return zenoh.handlers.Callback(fn, indirect=False)
    except TypeError:  # pragma: no cover - a zenoh without the (unstable) flag
        return zenoh.handlers.Callback(fn)


class _Worker(Generic[T]):
    """A bounded queue that drops its oldest item when full, drained by one daemon thread.

    ``push`` is what runs on zenoh's thread: it never blocks for longer than a lock.
    ``fn`` runs on the worker thread inside a guard that logs and counts exceptions.

    Why not zenoh's own ``handlers.RingChannel`` (which ``lensd ros-echo`` uses, where a
    drop costs nothing): a ring channel drops silently. Here every drop is counted in the
    bus statistics (status ``bus.dropped``, a subscriber that falls behind is visible), and
    a dropped *query* is answered (``on_drop``: "busy") instead of leaving its client to
    time out. RingChannel has no hook for either.
    """

    def __init__(
        self,
        name: str,
        fn: Callable[[T], None],
        maxsize: int,
        stats: Stats,
        on_drop: Callable[[T], None] | None = None,
    ) -> None:
        if maxsize < 1:
            raise ValueError("maxsize must be >= 1")
        self.name = name
        self._fn = fn
        self._maxsize = maxsize
        self._stats = stats
        self._on_drop = on_drop
        self._q: collections.deque[T] = collections.deque()
        self._cv = threading.Condition()
        self._stopping = False
        self.dropped = 0
        self.received = 0
        self._thread = threading.Thread(target=self._run, name=f"lensd-bus:{name}", daemon=True)
        self._thread.start()

    def push(self, item: T) -> None:
        dropped: T | None = None
        with self._cv:
            if self._stopping:
                return
            if len(self._q) >= self._maxsize:
                dropped = self._q.popleft()
                self.dropped += 1
            self._q.append(item)
            self.received += 1
            self._cv.notify()
        if dropped is not None:
            self._stats.add("dropped")
            if self._on_drop is not None:
                self._on_drop(dropped)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._stopping:
                    self._cv.wait()
                if self._stopping:
                    return
                item = self._q.popleft()
            try:
                self._fn(item)
            except Exception:
                self._stats.add("callback_errors")
                _log.exception("bus callback failed", handler=self.name)

    def stop(self, timeout: float = 1.0) -> list[T]:
        """Stop the thread; returns the items never handled."""
        with self._cv:
            self._stopping = True
            left = list(self._q)
            self._q.clear()
            self._cv.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        return left


class Publisher:
    """Publishes one lensd message type on one key; remembers the last message.

    :meth:`put` takes a message body (see the builders in :mod:`lensd.bus.protocol`),
    adds the header (``schema``, ``robot_id``, per-key ``seq`` from 0, ``stamp``,
    ``mono``), validates, encodes and sends it. Thread-safe.
    """

    def __init__(self, bus: Bus, name: str, schema: str, serve_latest: bool, express: bool) -> None:
        if schema not in protocol.SCHEMAS:
            raise ValueError(f"unknown schema {schema!r}")
        self.name = name
        self.schema = schema
        self.key = bus.key(name)  # raises without a robot_id
        self.robot_id: str = bus.robot_id or ""
        self.encoding = protocol.encoding_for(schema)
        self._bus = bus
        self._lock = threading.Lock()
        self._seq = 0
        self._last: dict[str, Any] | None = None
        # Read without the lock by the latest-value queryable on zenoh's thread: a
        # single attribute read is atomic, and that thread must never wait on put().
        self._last_bytes: bytes | None = None
        self._pub = bus.session.declare_publisher(
            self.key,
            encoding=self.encoding,
            congestion_control=zenoh.CongestionControl.DROP,
            express=express,
        )
        self._latest = bus._declare_direct_queryable(self.key, self._serve_latest) if serve_latest else None

    def put(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """Stamp, validate, encode and publish; returns the full message sent.

        Raises :class:`lensd.bus.protocol.ProtocolError` for an invalid body (a bug in the
        caller). A network-side failure is logged and counted, not raised: a daemon
        must not stop estimating places because nobody can hear it.
        """
        with self._lock:
            msg = protocol.stamp(body, self.schema, self.robot_id, self._seq)
            # The seq is spent before encoding: a message that cannot be encoded leaves a
            # gap a subscriber can see, and is counted, never silence.
            self._seq += 1
            try:
                data = protocol.encode(msg)
            except Exception as exc:  # ProtocolError, or msgpack's own refusal of a value
                self._bus.stats.add("publish_errors")
                _log.warning("publish failed: message not encodable", key=self.key, seq=msg["seq"], error=describe(exc))
                if isinstance(exc, protocol.ProtocolError):
                    raise
                raise protocol.ProtocolError(protocol.BAD_VALUE, describe(exc)) from None
            self._last, self._last_bytes = msg, data
            try:
                self._pub.put(data, encoding=self.encoding)
            except zenoh.ZError as exc:
                self._bus.stats.add("publish_errors")
                _log.warning("publish failed", key=self.key, error=str(exc))
                return msg
        self._bus.stats.add("published")
        return msg

    @property
    def last(self) -> dict[str, Any] | None:
        """The last message published (with its header), or None."""
        with self._lock:
            return self._last

    @property
    def has_subscribers(self) -> bool:
        """Whether any subscriber (here or remote) currently matches this key."""
        try:
            status: Any = self._pub.matching_status
        except zenoh.ZError:
            return False
        # zenoh-python 1.10 returns a MatchingStatus object (always truthy) although
        # its stub says bool: read .matching when there is one.
        return bool(getattr(status, "matching", status))

    @property
    def next_seq(self) -> int:
        with self._lock:
            return self._seq

    def _serve_latest(self, query: zenoh.Query) -> None:
        data = self._last_bytes
        if data is not None:
            query.reply(self.key, data, encoding=self.encoding)

    def undeclare(self) -> None:
        for ent in (self._latest, self._pub):
            if ent is not None:
                try:
                    ent.undeclare()
                except zenoh.ZError:
                    pass


class Subscription:
    """A subscriber (data or liveliness) and the worker that runs its callback."""

    def __init__(self, zsub: Any, worker: _Worker[Any]) -> None:
        self._zsub = zsub
        self._worker = worker

    @property
    def dropped(self) -> int:
        """Samples thrown away because the callback fell behind."""
        return self._worker.dropped

    @property
    def received(self) -> int:
        return self._worker.received

    def undeclare(self) -> None:
        try:
            self._zsub.undeclare()
        except zenoh.ZError:
            pass
        self._worker.stop()


class Queryable:
    """A queryable and the worker that runs its handler."""

    def __init__(self, zq: Any, worker: _Worker[Any]) -> None:
        self._zq = zq
        self._worker = worker

    def undeclare(self) -> None:
        try:
            self._zq.undeclare()
        except zenoh.ZError:
            pass
        for q in self._worker.stop():
            q.drop()


class Token:
    """A liveliness token; :meth:`undeclare` is idempotent."""

    def __init__(self, key: str, ztoken: Any) -> None:
        self.key = key
        self._ztoken = ztoken
        self._lock = threading.Lock()

    def undeclare(self) -> None:
        with self._lock:
            ztoken, self._ztoken = self._ztoken, None
        if ztoken is not None:
            try:
                ztoken.undeclare()
            except zenoh.ZError:
                pass


QUERY_ROUTING_TIMEOUT_S = 600.0
"""The longest a query to this session's queryables may take (the daemon's longest
request, a teach stop, is bounded by its asker's timeout, at most this)."""


def zenoh_config(zcfg: ZenohConfig, max_message_bytes: int | None = None, *,
                 robot_id: str | None = None, prefix: str | None = None) -> zenoh.Config:
    """The zenoh.Config for a :class:`lensd.config.ZenohConfig`, every relevant key
    written explicitly (pitfall 4), via ``insert_json5`` on zenoh's own default config.

    The security keys (``zenoh.tls``, ``zenoh.auth``, ``zenoh.access``) map onto
    zenoh's ``transport/link/tls``, ``transport/auth/usrpwd`` and ``access_control``;
    generated access rules need the ``robot_id`` (and ``prefix``, default the
    config's key_prefix) whose keys they protect. Raises :class:`ConfigError` for a
    security file that would not protect what it says (the checks of
    :func:`lensd.config.load_config`, repeated for a ZenohConfig made in code), and
    :class:`BusError` for generated rules without a robot id.
    """
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(zcfg.mode))
    listen = [] if zcfg.mode == "client" else list(zcfg.listen)
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(list(zcfg.connect)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(zcfg.scouting)))
    c.insert_json5("scouting/gossip/enabled", json.dumps(bool(zcfg.gossip)))
    # a query routed to a queryable of this session is answered "Timeout" by zenoh after this
    # (default 10 s) whatever the asker's own timeout: a teach stop with a big positions CSV
    # may take longer, within the asker's --timeout; the asker's timeout still ends its wait
    c.insert_json5("queries_default_timeout", json.dumps(int(QUERY_ROUTING_TIMEOUT_S * 1000)))
    if max_message_bytes is not None:
        c.insert_json5("transport/link/rx/max_message_size", json.dumps(int(max_message_bytes)))
    tls = zcfg.tls
    files = {f"tls.{k}": v for k, v in tls.files().items() if isinstance(v, str)}
    if zcfg.auth.dictionary_file:
        files["auth.dictionary_file"] = zcfg.auth.dictionary_file
    for key, path in files.items():
        problem = file_problem(path) or content_problem(key, path)
        if problem:
            raise ConfigError.bad_value("zenoh." + key, path, problem)
    for key, path in tls.files().items():
        c.insert_json5(f"transport/link/tls/{key}", json.dumps(os.path.expanduser(path)))
    if tls.files() or tls.enable_mtls:
        c.insert_json5("transport/link/tls/enable_mtls", json.dumps(bool(tls.enable_mtls)))
        c.insert_json5("transport/link/tls/verify_name_on_connect", json.dumps(bool(tls.verify_name_on_connect)))
    auth = zcfg.auth
    if auth.user:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(auth.user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(_read_secret(auth.password_file, "zenoh.auth.password_file")))
    if auth.dictionary_file:
        c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(os.path.expanduser(auth.dictionary_file)))
    acl = zcfg.access
    if acl.enabled:
        if acl.file:
            text = _read_secret(acl.file, "zenoh.access.file", first_line=False)
            try:
                c.insert_json5("access_control", text)
            except zenoh.ZError as exc:
                raise ConfigError.bad_value("zenoh.access.file", acl.file,
                                            f"is not a zenoh access_control object: {_short(exc)}") from None
            c.insert_json5("access_control/enabled", "true")
        else:
            if robot_id is None:
                raise BusError("zenoh.access.enabled: the generated access rules protect one robot's keys, and this session has no robot_id")
            rules = access_control(zcfg.key_prefix if prefix is None else prefix, robot_id,
                                   acl.map_loaders, acl.map_loader_certs)
            c.insert_json5("access_control", json.dumps(rules))
    return c


def _read_secret(path: str, key: str, first_line: bool = True) -> str:
    """The password (first line) or whole text of a security file; a file that cannot give
    one is a :class:`ConfigError` naming ``key`` (exit 78: systemd does not restart)."""
    try:
        text = open(os.path.expanduser(path), encoding="utf-8").read()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError.bad_value(key, path, f"cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    if not first_line:
        return text
    lines = text.splitlines()
    secret = lines[0].strip() if lines else ""
    if not secret:
        raise ConfigError.bad_value(key, path, "is empty: its first line is the password")
    return secret


def _security_key(zcfg: ZenohConfig, reason: str) -> str | None:
    """The lensd key a zenoh refusal at open is about, or None when it is not a security setting."""
    low = reason.lower()
    if "unable to connect" in low:  # nothing reachable: not a setting (a client's BusError, 69)
        return None
    if any(w in low for w in ("tls listener", "tls server", "tls client", "certificate", "private key", "keymismatch",
                              "keys may not be consistent", "root ca")):
        t = zcfg.tls
        if "private key" in low or "keymismatch" in low or "keys may not be consistent" in low:
            return "zenoh.tls.listen_private_key" if t.listen_private_key else "zenoh.tls.connect_private_key"
        if "listener" in low and t.listen_certificate:
            return "zenoh.tls.listen_certificate"
        if t.root_ca_certificate:
            return "zenoh.tls.root_ca_certificate"
        return "zenoh.tls.listen_certificate" if t.listen_certificate else "zenoh.tls.connect_certificate"
    if "usrpwd" in low or "user-password" in low or "dictionary" in low:
        return "zenoh.auth.dictionary_file" if zcfg.auth.dictionary_file else "zenoh.auth.password_file"
    if any(w in low for w in ("acl", "access control", "access_control", "json5", "policy", "subject", "rule")):
        return "zenoh.access.file" if zcfg.access.file else "zenoh.access.enabled"
    return None


READ_QUERY_KEYS = ("*/*", "*/map/event")
"""Query key expressions (below the prefix) anyone admitted may ask: every robot's
one-chunk keys (place, pose, power, status, map, ...) and map/event -- but not
map/load, which is two chunks under the robot and so is not included in these."""


def access_control(prefix: str, robot_id: str, map_loaders: tuple[str, ...] | list[str] = (),
                   map_loader_certs: tuple[str, ...] | list[str] = ()) -> dict[str, Any]:
    """zenoh ``access_control`` rules for the robot's own session.

    zenoh decides per message: a deny rule whose key expression *includes* the
    message's wins; otherwise, with ``default_permission = "deny"``, an allow rule
    must include it. Allow-listing is the only safe way for queries, whose key may
    carry wildcards: a deny rule on ``lensd/r1/map/load`` would not stop a query on
    ``lensd/*/map/load`` or ``lensd/**``, which reaches the same queryable. So:

    - ``robot-out`` (egress, everyone): this daemon's puts, replies, queryables and
      liveliness token under ``<prefix>/<robot>/**``;
    - ``read-declare`` (ingress, everyone): subscribing to ``<prefix>/**``, and
      liveliness subscribers and queries there;
    - ``read-query`` (ingress, everyone): queries included in :data:`READ_QUERY_KEYS`
      -- ``lensd/r1/status``, ``lensd/*/*`` yes; ``lensd/*/map/load``, ``lensd/**`` no;
    - ``map-load`` (ingress, the named users / certificate common names only): the
      exact keys ``<prefix>/<robot>/map/load`` (``lensd map push`` asks it so) and
      ``<prefix>/<robot>/map/teach`` (``lensd teach``).

    Everything else is denied: no other session may publish, answer queries or hold
    a liveliness token under this robot's keys through this session, and traffic
    for other robots is not relayed (give a fleet a router, with rules of its own).
    """
    base = f"{prefix}/{robot_id}"
    rules: list[dict[str, Any]] = [
        {"id": "robot-out", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "reply", "declare_queryable", "liveliness_token"],
         "key_exprs": [f"{base}/**"]},
        {"id": "read-declare", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{prefix}/**"]},
        {"id": "read-query", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [f"{prefix}/{k}" for k in READ_QUERY_KEYS]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]
    policies: list[dict[str, Any]] = [{"id": "everyone", "rules": ["robot-out", "read-declare", "read-query"], "subjects": ["anyone"]}]
    loaders = []
    if map_loaders:
        subjects.append({"id": "map-loader-users", "usernames": list(map_loaders)})
        loaders.append("map-loader-users")
    if map_loader_certs:
        subjects.append({"id": "map-loader-certs", "cert_common_names": list(map_loader_certs)})
        loaders.append("map-loader-certs")
    if loaders:
        rules.append({"id": "map-load", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
                      # teaching replaces the map too: the same users may (map.allow_teach)
                      "key_exprs": [f"{base}/{protocol.KEY_MAP_LOAD}", f"{base}/{protocol.KEY_MAP_TEACH}"]})
        policies.append({"id": "map-loaders", "rules": ["map-load"], "subjects": loaders})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


_zenoh_log_started = False


def _maybe_enable_zenoh_log() -> None:
    """Pitfall 5: zenoh's logging only on explicit request, never by default."""
    global _zenoh_log_started
    level = os.environ.get("LENSD_ZENOH_LOG", "")
    if level and not _zenoh_log_started:
        _zenoh_log_started = True
        zenoh.init_log_from_env_or(level)


def _register_exit_guard(bus: Bus) -> Callable[[], None]:
    ref = weakref.ref(bus)

    def guard() -> None:
        b = ref()
        if b is not None and not b.closed:
            _log.warning("bus was not closed; closing it at exit", zid=b.zid)
            b.close()

    hook = getattr(threading, "_register_atexit", None)
    try:
        if hook is None:
            raise AttributeError
        hook(guard)
    except (AttributeError, RuntimeError):
        atexit.register(guard)
    return guard


class Bus:
    """One zenoh session with lensd's key layout ``<prefix>/<robot_id>/<name>``.

    Use as a context manager, or call :meth:`close` (idempotent) on every path.
    ``robot_id`` may be None for a pure client (``lensd watch``), which can then
    subscribe and get but not publish.
    """

    def __init__(self, session: zenoh.Session, robot_id: str | None, prefix: str) -> None:
        self.session = session
        self.robot_id = robot_id
        self.prefix = prefix
        self.stats = Stats()
        self.zid = str(session.zid())
        self._lock = threading.Lock()
        self._closed = False
        self._entities: list[Any] = []  # things with .undeclare(), in declaration order
        self._err_seq = 0
        _register_exit_guard(self)

    @classmethod
    def open(cls, zcfg: ZenohConfig, robot_id: str | None = None, prefix: str | None = None, *,
             max_message_bytes: int | None = None) -> Bus:
        """Open a session as configured. ``prefix`` defaults to ``zcfg.key_prefix``.
        ``max_message_bytes`` caps what zenoh itself will reassemble from the network
        (zenoh's default is 1 GiB), so an oversize payload is dropped by the transport
        before it costs memory.

        Raises :class:`BusError` (with zenoh's reason) if zenoh refuses: an endpoint
        already in use, nothing reachable for a client, a malformed endpoint.
        """
        _maybe_enable_zenoh_log()
        try:
            session = zenoh.open(zenoh_config(zcfg, max_message_bytes, robot_id=robot_id, prefix=prefix))  # can raise on a bad endpoint
        except zenoh.ZError as exc:
            reason = _short(exc)
            key = _security_key(zcfg, str(exc))
            if key is not None:  # a security setting zenoh cannot use: fail closed, as a config error
                value = {"zenoh.access.enabled": True}.get(key) or _config_value(zcfg, key)
                raise ConfigError.bad_value(key, value, f"zenoh refuses it: {reason}") from None
            raise BusError(f"cannot open zenoh session ({zcfg.mode}): {reason}") from None
        return cls(session, robot_id, zcfg.key_prefix if prefix is None else prefix)

    # -- state ---------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    def key(self, name: str) -> str:
        """This robot's key for ``name``: ``<prefix>/<robot_id>/<name>``."""
        if self.robot_id is None:
            raise BusError("this bus has no robot_id: it cannot publish or serve")
        return protocol.key(self.prefix, self.robot_id, name)

    def _track(self, ent: T) -> T:
        with self._lock:
            if self._closed:
                undeclare = getattr(ent, "undeclare", None)
                if undeclare:
                    undeclare()
                raise BusError("bus is closed")
            self._entities.append(ent)
        return ent

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("bus is closed")

    # -- the daemon's side -----------------------------------------------------------

    def publisher(self, name: str, schema: str, *, serve_latest: bool = True, express: bool = False) -> Publisher:
        """A publisher on ``<prefix>/<robot_id>/<name>`` for messages of ``schema``.

        With ``serve_latest`` a queryable on the same key answers ``get`` with the last
        message (late joiners). Turn it off when the daemon declares its own queryable
        on that key (e.g. a ``status`` handler that builds a fresh status).
        """
        self._check_open()
        return self._track(Publisher(self, name, schema, serve_latest, express))

    def encode(self, schema: str, body: Mapping[str, Any], seq: int = 0) -> tuple[bytes, str]:
        """A query reply from a message body: stamped with this bus's robot id, validated
        and encoded — the one place replies are stamped, as :meth:`Publisher.put` is for
        samples. Returns ``(payload, encoding)``, what a queryable handler returns."""
        return protocol.encode(protocol.stamp(body, schema, self.robot_id or "", seq)), protocol.encoding_for(schema)

    def queryable(self, name: str, handler: QueryHandler, *, maxsize: int = 16,
                  max_payload: int | None = None) -> Queryable:
        """Serve ``<prefix>/<robot_id>/<name>`` with ``handler(params, payload)``.

        The handler runs on a worker thread, never on zenoh's. It returns
        ``(payload_bytes, encoding)`` to reply, None to send no reply, or raises:
        :class:`QueryError` for a refusal, anything else for a bug (logged with a
        traceback); either way the querier gets a ``lensd.error/1`` error reply.
        Queries beyond ``maxsize`` waiting are refused oldest first with "busy". A query
        payload over ``max_payload`` bytes is refused ("too_large") before it is copied.
        """
        self._check_open()
        key = self.key(name)

        def serve(query: zenoh.Query) -> None:
            try:
                params = _params(query.parameters)
                zp = query.payload
                if zp is not None and max_payload is not None and len(zp) > max_payload:
                    raise QueryError(f"payload of {len(zp)} bytes is over the limit of {max_payload}", "too_large")
                payload = zp.to_bytes() if zp is not None else None
                result = handler(params, payload)
                if result is not None:
                    data, encoding = result
                    query.reply(key, data, encoding=encoding)
            except QueryError as exc:
                self.stats.add("query_errors")
                _log.debug("query refused", key=key, reason=exc.reason)
                self._reply_error(query, key, exc.error, exc.reason)
            except Exception as exc:
                self.stats.add("query_errors")
                self.stats.add("callback_errors")
                _log.exception("query handler failed", key=key)
                self._reply_error(query, key, "internal", f"{type(exc).__name__}: {exc}")
            finally:
                query.drop()

        def refuse(query: zenoh.Query) -> None:
            self._reply_error(query, key, "busy", "too many queries waiting")
            query.drop()

        worker: _Worker[zenoh.Query] = _Worker(f"query {key}", serve, maxsize, self.stats, on_drop=refuse)

        def on_query(query: zenoh.Query) -> None:
            self.stats.add("queries")
            worker.push(query)

        try:
            zq = self.session.declare_queryable(key, _zcallback(_guarded(on_query, self.stats, key)))
        except BaseException:
            worker.stop()
            raise
        return self._track(Queryable(zq, worker))

    def _declare_direct_queryable(self, key: str, fn: Callable[[zenoh.Query], None]) -> Any:
        """A queryable whose (tiny, non-blocking) handler runs on zenoh's thread."""

        def on_query(query: zenoh.Query) -> None:
            self.stats.add("queries")
            try:
                fn(query)
            finally:
                query.drop()

        return self.session.declare_queryable(key, _zcallback(_guarded(on_query, self.stats, key)))

    def _reply_error(self, query: zenoh.Query, key: str, error: str, reason: str) -> None:
        with self._lock:
            seq = self._err_seq
            self._err_seq += 1
        msg = protocol.stamp(protocol.error_body(error, reason, key), protocol.SCHEMA_ERROR, self.robot_id or "", seq)
        try:
            query.reply_err(protocol.encode(msg), encoding=protocol.encoding_for(protocol.SCHEMA_ERROR))
        except zenoh.ZError as exc:
            _log.debug("error reply not sent", key=key, error=str(exc))

    def liveliness_token(self, name: str = protocol.KEY_ALIVE) -> Token:
        """Declare ``<prefix>/<robot_id>/<name>``: present while this session lives
        (or until :meth:`Token.undeclare`). Watchers see it vanish when the daemon
        exits, crashes or loses the network: zenoh tracks it per session."""
        self._check_open()
        key = self.key(name)
        return self._track(Token(key, self.session.liveliness().declare_token(key)))

    def alive_tokens(self, keyexpr: str, timeout: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens matching ``keyexpr`` that are alive now (a
        liveliness query, answered by the sessions and routers this one reaches)."""
        self._check_open()
        try:
            return sorted({str(r.ok.key_expr) for r in self.session.liveliness().get(keyexpr, timeout=timeout)
                           if r.ok is not None})
        except zenoh.ZError as exc:
            raise BusError(f"liveliness get {keyexpr!r} failed: {_short(exc)}") from None

    # -- the client's side -------------------------------------------------------------

    def subscribe(self, keyexpr: str, callback: Callable[[Received], None], *, maxsize: int = 256) -> Subscription:
        """Call ``callback(Received)`` for each sample on ``keyexpr`` (a full key
        expression, e.g. ``lensd/*/place``), on a worker thread; when it falls
        ``maxsize`` behind, the oldest samples are dropped and counted."""
        self._check_open()
        worker: _Worker[Received] = _Worker(f"sub {keyexpr}", callback, maxsize, self.stats)

        def on_sample(sample: zenoh.Sample) -> None:
            self.stats.add("received")
            worker.push(
                Received(
                    key=str(sample.key_expr),
                    payload=sample.payload.to_bytes(),
                    encoding=str(sample.encoding),
                    kind="delete" if sample.kind == zenoh.SampleKind.DELETE else "put",
                )
            )

        try:
            zsub = self.session.declare_subscriber(keyexpr, _zcallback(_guarded(on_sample, self.stats, keyexpr)))
        except BaseException:
            worker.stop()
            raise
        return self._track(Subscription(zsub, worker))

    def subscribe_liveliness(
        self, keyexpr: str, callback: Callable[[str, bool], None], *, history: bool = True, maxsize: int = 256
    ) -> Subscription:
        """Call ``callback(key, alive)`` as liveliness tokens on ``keyexpr`` appear
        (True) and disappear (False); with ``history`` the ones already present are
        reported at once."""
        self._check_open()
        worker: _Worker[tuple[str, bool]] = _Worker(
            f"liveliness {keyexpr}", lambda item: callback(*item), maxsize, self.stats
        )

        def on_sample(sample: zenoh.Sample) -> None:
            self.stats.add("received")
            worker.push((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        try:
            zsub = self.session.liveliness().declare_subscriber(
                keyexpr, _zcallback(_guarded(on_sample, self.stats, keyexpr)), history=history
            )
        except BaseException:
            worker.stop()
            raise
        return self._track(Subscription(zsub, worker))

    def get(
        self,
        keyexpr: str,
        params: Mapping[str, str] | str | None = None,
        payload: bytes | None = None,
        timeout: float = 2.0,
        *,
        encoding: str | None = None,
    ) -> list[Reply]:
        """Query every matching queryable and wait (up to ``timeout`` s) for all replies.

        No consolidation: with ``lensd/*/status`` each robot's reply comes back.
        """
        self._check_open()
        if isinstance(params, Mapping):
            params = {str(k): str(v) for k, v in params.items()}
        selector = zenoh.Selector(keyexpr, zenoh.Parameters(params)) if params else zenoh.Selector(keyexpr)
        kwargs: dict[str, Any] = {}
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = encoding or protocol.OCTET_STREAM
        replies: list[Reply] = []
        try:
            handler = self.session.get(
                selector,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout,
                **kwargs,
            )
            for r in handler:
                if r.ok is not None:
                    s = r.ok
                    replies.append(Reply(True, str(s.key_expr), s.payload.to_bytes(), str(s.encoding)))
                else:
                    e = r.err
                    replies.append(Reply(False, None, e.payload.to_bytes(), str(e.encoding)))
        except zenoh.ZError as exc:
            raise BusError(f"get {keyexpr!r} failed: {_short(exc)}") from None
        return replies

    # -- lifecycle -----------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare everything and close the session. Safe to call twice, from any thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
        for ent in reversed(entities):
            try:
                ent.undeclare()
            except Exception:  # closing must get to the end whatever happens
                _log.debug("undeclare failed during close", exc_info=True)
        try:
            self.session.close()
        except zenoh.ZError as exc:
            _log.debug("session close failed", error=str(exc))

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _guarded(fn: Callable[[Any], None], stats: Stats, what: str) -> Callable[[Any], None]:
    """What zenoh calls: never lets an exception reach zenoh (pitfall 3)."""

    def call(arg: Any) -> None:
        try:
            fn(arg)
        except Exception:
            stats.add("callback_errors")
            _log.exception("bus handler failed", key=what)

    return call


def _params(parameters: Any) -> dict[str, str]:
    """zenoh Parameters -> dict (a repeated name keeps its last value)."""
    return {str(k): str(v) for k, v in iter(parameters)}


def _short(exc: BaseException) -> str:
    """zenoh's message without the build paths of its own source (' at /root/.cargo/...rs:123.')."""
    return clean_zenoh_reason(str(exc))


def _config_value(zcfg: ZenohConfig, key: str) -> object:
    node: Any = zcfg
    for part in key.split(".")[1:]:
        node = getattr(node, part, None)
    return node
