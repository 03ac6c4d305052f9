"""The zenoh adapter against real zenoh sessions on loopback.

Every session listens or connects on an explicit ``tcp/127.0.0.1:<port>`` endpoint
(ports picked at random in a high range, retried if taken) with multicast and gossip
scouting off, so nothing leaves the machine. Every bus is closed by the ``buses``
fixture, whatever the test did.
"""
from __future__ import annotations

import argparse
import io
import json
import random
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pytest

from lensd.bus import protocol as P
from lensd.bus.session import Bus, BusError, QueryError, Received, zenoh_config
from lensd.cli.main import build_parser
from lensd.config import ZenohConfig

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    for _ in range(100):
        port = random.randint(20000, 60999)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def wait_until(cond: Callable[[], Any], timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


class Buses:
    """Opens buses on loopback and closes them all at teardown."""

    def __init__(self) -> None:
        self.opened: list[Bus] = []

    def listener(self, robot_id: str | None = "r1", mode: str = "peer") -> tuple[Bus, str]:
        last: Exception | None = None
        for _ in range(10):
            ep = f"tcp/127.0.0.1:{_free_port()}"
            try:
                bus = Bus.open(ZenohConfig(mode=mode, listen=(ep,), scouting=False, gossip=False), robot_id)
            except BusError as exc:  # port taken between the probe and zenoh's bind
                last = exc
                continue
            self.opened.append(bus)
            return bus, ep
        raise AssertionError(f"could not open a listener: {last}")

    def client(self, ep: str, robot_id: str | None = None) -> Bus:
        bus = Bus.open(ZenohConfig(mode="client", listen=(), connect=(ep,), scouting=False, gossip=False), robot_id)
        self.opened.append(bus)
        return bus

    def close(self) -> None:
        for bus in reversed(self.opened):
            bus.close()


@pytest.fixture
def buses() -> Iterator[Buses]:
    b = Buses()
    try:
        yield b
    finally:
        b.close()


def place(i: int, **kw: Any) -> dict[str, Any]:
    body = dict(
        bin=i, bin_start_us=i * 1_000_000, bin_end_us=(i + 1) * 1_000_000, status="ok", place=i % 5,
        name=f"p{i % 5}", position=(float(i), 0.5), score=0.9, margin=0.2, top_k=[(i % 5, 0.9), (0, 0.7)],
        bins_seen=i + 1, sequence_length=4, spikes=40, map_id="m1",
    )
    body.update(kw)
    return P.place_body(**body)


def status(state: str = "running") -> dict[str, Any]:
    return P.status_body(
        state=state,
        device={"backend": "sim", "name": "synthetic", "detail": None},
        map=P.map_summary(map_id="m1", places=5, shape=(9, 12, 5), source="demo"),
        rates={"bins_per_s": 1.0, "input_events_per_s": 1000.0, "output_spikes_per_s": 40.0},
        counters={"bins": 3, "estimates": 2, "no_estimates": 1, "maps_loaded": 1, "maps_rejected": 0, "errors": 0},
        last_error=None,
        uptime_s=3.5,
        version="0.1.0",
    )


# --- configuration of the session -------------------------------------------------------


def test_zenoh_config_writes_listen_and_scouting_explicitly() -> None:
    c = zenoh_config(ZenohConfig())
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    # A client never listens, even when the config's listen list is not empty.
    c = zenoh_config(ZenohConfig(mode="client", connect=("tcp/127.0.0.1:7447",)))
    assert json.loads(c.get_json("listen/endpoints")) == []
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_open_failure_is_a_bus_error(buses: Buses) -> None:
    _, ep = buses.listener()
    with pytest.raises(BusError, match="cannot open"):
        Bus.open(ZenohConfig(listen=(ep,), gossip=False), "r2")  # address in use
    dead = f"tcp/127.0.0.1:{_free_port()}"
    with pytest.raises(BusError):
        Bus.open(ZenohConfig(mode="client", connect=(dead,), gossip=False))


# --- publish / subscribe / get -------------------------------------------------------------


def test_publish_subscribe_round_trip_with_increasing_seq(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    client = buses.client(ep)
    got: list[Received] = []
    client.subscribe("lensd/*/place", got.append)
    pub = daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    assert wait_until(lambda: pub.has_subscribers)
    sent = [pub.put(place(i)) for i in range(5)]
    assert wait_until(lambda: len(got) == 5)
    msgs = [r.decode(P.SCHEMA_PLACE) for r in got]
    assert [m["seq"] for m in msgs] == [0, 1, 2, 3, 4]
    assert all(r.key == "lensd/r1/place" and r.encoding == "application/msgpack;lensd.place/1" for r in got)
    assert msgs[3]["place"] == 3 and msgs[3]["robot_id"] == "r1" and msgs[3]["position"] == [3.0, 0.5]
    assert msgs == sent
    assert [m["mono"] for m in msgs] == sorted(m["mono"] for m in msgs)


def test_numpy_values_are_published_as_plain_numbers(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    pub = daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    msg = pub.put(place(0, place=np.int64(2), score=np.float32(0.5), spikes=np.int32(7), top_k=np.array([[2, 0.5]])))
    assert msg["place"] == 2 and type(msg["place"]) is int and msg["top_k"] == [[2, 0.5]]
    with pytest.raises(P.ProtocolError):
        pub.put({"bin": 0})  # a bug in the caller is loud


def test_late_joiner_gets_the_last_message_at_once(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    pub = daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    st = daemon.publisher(P.KEY_STATUS, P.SCHEMA_STATUS)
    for i in range(3):
        pub.put(place(i))
    st.put(status())
    late = buses.client(ep)
    replies = late.get("lensd/*/*", timeout=2.0)
    by_key = {r.key: r.decode() for r in replies if r.ok}
    assert by_key["lensd/r1/place"]["seq"] == 2 and by_key["lensd/r1/place"]["bin"] == 2
    assert by_key["lensd/r1/status"]["state"] == "running"
    # Nothing published yet: no reply rather than an error.
    daemon.publisher(P.KEY_POSE, P.SCHEMA_POSE)
    assert late.get("lensd/r1/pose", timeout=1.0) == []


def test_queryable_that_raises_gives_an_error_reply_and_the_session_keeps_working(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    client = buses.client(ep)

    def handler(params: dict[str, str], payload: bytes | None) -> tuple[bytes, str]:
        if "boom" in params:
            raise RuntimeError("kaboom")
        if params.get("format") == "forbidden":
            raise QueryError("remote load disabled")
        return b"echo:" + (payload or b"") + params.get("x", "").encode(), "text/plain"

    daemon.queryable("echo", handler)
    [r] = client.get("lensd/r1/echo", {"boom": "1"}, timeout=2.0)
    assert not r.ok and "kaboom" in r.error_reason()
    err = r.decode(P.SCHEMA_ERROR)
    assert err["error"] == "internal" and err["key"] == "lensd/r1/echo"
    [r] = client.get("lensd/r1/echo", "format=forbidden", timeout=2.0)
    assert not r.ok and r.error_reason() == "remote load disabled"
    [r] = client.get("lensd/r1/echo", {"x": "y"}, payload=b"abc", timeout=2.0)
    assert r.ok and r.payload == b"echo:abcy" and r.encoding == "text/plain"
    assert daemon.stats.as_dict()["query_errors"] == 2
    # and publish/subscribe on the same session still works
    got: list[Received] = []
    client.subscribe("lensd/r1/status", got.append)
    st = daemon.publisher(P.KEY_STATUS, P.SCHEMA_STATUS)
    assert wait_until(lambda: st.has_subscribers)
    st.put(status())
    assert wait_until(lambda: len(got) == 1)


def test_subscriber_callback_that_raises_is_counted_not_fatal(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    client = buses.client(ep)
    seen: list[int] = []

    def bad(r: Received) -> None:
        seen.append(1)
        raise ValueError("subscriber bug")

    client.subscribe("lensd/r1/place", bad)
    pub = daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    assert wait_until(lambda: pub.has_subscribers)
    for i in range(3):
        pub.put(place(i))
    assert wait_until(lambda: client.stats.as_dict()["callback_errors"] == 3)
    assert len(seen) == 3


@pytest.mark.parametrize("where", ["remote", "same session"])
def test_slow_subscriber_does_not_stall_the_publisher(buses: Buses, where: str) -> None:
    daemon, ep = buses.listener("r1")
    sub_bus = buses.client(ep) if where == "remote" else daemon
    release = threading.Event()
    slow_seen: list[int] = []
    fast_seen: list[int] = []

    def slow(r: Received) -> None:
        slow_seen.append(r.decode()["seq"])
        release.wait(5.0)  # stuck until the publisher is done

    slow_sub = sub_bus.subscribe("lensd/r1/place", slow, maxsize=8)
    # A consumer that keeps up (its queue holds the whole burst) sees every message.
    sub_bus.subscribe("lensd/r1/place", lambda r: fast_seen.append(r.decode()["seq"]), maxsize=1000)
    pub = daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    assert wait_until(lambda: pub.has_subscribers)
    n = 400  # well past zenoh's 256-sample default channel
    t0 = time.monotonic()
    for i in range(n):
        pub.put(place(i))
    elapsed = time.monotonic() - t0
    assert elapsed < 3.0
    assert wait_until(lambda: len(fast_seen) == n, timeout=5.0), len(fast_seen)
    assert fast_seen == list(range(n))
    release.set()
    # The slow callback saw at most the one it was stuck on plus a full queue (8) of
    # the newest; everything else was dropped, oldest first, and counted.
    assert wait_until(lambda: slow_seen[-8:] == list(range(n - 8, n)))
    assert len(slow_seen) in (8, 9) and slow_seen == sorted(set(slow_seen))
    assert slow_sub.dropped == n - len(slow_seen)
    assert sub_bus.stats.as_dict()["dropped"] == n - len(slow_seen)


# --- liveliness, routers -------------------------------------------------------------------


def test_liveliness_token_appears_and_disappears(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    daemon.liveliness_token()
    watcher = buses.client(ep)
    events: list[tuple[str, bool]] = []
    watcher.subscribe_liveliness("lensd/*/alive", lambda k, alive: events.append((k, alive)), history=True)
    assert wait_until(lambda: events == [("lensd/r1/alive", True)])  # present before we subscribed
    daemon.close()
    assert wait_until(lambda: events[-1:] == [("lensd/r1/alive", False)])


def test_two_clients_through_a_router(buses: Buses) -> None:
    router, ep = buses.listener(None, mode="router")
    daemon = buses.client(ep, robot_id="r7")
    watcher = buses.client(ep)
    got: list[Received] = []
    alive: list[tuple[str, bool]] = []
    watcher.subscribe("lensd/**", got.append)
    watcher.subscribe_liveliness("lensd/*/alive", lambda k, a: alive.append((k, a)))
    daemon.liveliness_token()
    pub = daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    assert wait_until(lambda: pub.has_subscribers)
    pub.put(place(0))
    pub.put(place(1))
    assert wait_until(lambda: len(got) == 2)
    assert [r.decode()["robot_id"] for r in got] == ["r7", "r7"]
    assert wait_until(lambda: alive == [("lensd/r7/alive", True)])
    [r] = watcher.get("lensd/r7/place", timeout=2.0)
    assert r.ok and r.decode()["seq"] == 1
    daemon.close()
    assert wait_until(lambda: alive[-1] == ("lensd/r7/alive", False))


# --- lifecycle ----------------------------------------------------------------------------


def test_close_is_idempotent_and_use_after_close_is_an_error(buses: Buses) -> None:
    daemon, _ = buses.listener("r1")
    daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    daemon.queryable("x", lambda p, b: None)
    daemon.liveliness_token()
    daemon.close()
    daemon.close()
    assert daemon.closed
    with pytest.raises(BusError):
        daemon.publisher(P.KEY_POSE, P.SCHEMA_POSE)
    with pytest.raises(BusError):
        daemon.get("lensd/**")


def test_context_manager_closes(buses: Buses) -> None:
    _, ep = buses.listener("r1")
    with Bus.open(ZenohConfig(mode="client", connect=(ep,), gossip=False)) as b:
        b.subscribe("lensd/**", lambda r: None)
    assert b.closed


def test_a_bus_left_open_does_not_hang_interpreter_exit(buses: Buses) -> None:
    """Raw zenoh with a Python-callback subscriber and no close hangs forever at exit."""
    _, ep = buses.listener("r1")
    script = textwrap.dedent(
        f"""
        from lensd.bus.session import Bus
        from lensd.config import ZenohConfig
        from lensd.bus import protocol as P
        bus = Bus.open(ZenohConfig(listen=(), connect=({ep!r},), gossip=False), "child")
        bus.subscribe("lensd/**", lambda r: None)
        bus.subscribe_liveliness("lensd/*/alive", lambda k, a: None)
        bus.queryable("q", lambda p, b: None)
        bus.liveliness_token()
        bus.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
        # A raw zenoh Python-callback subscriber: its non-daemon "pyo3-closure" thread
        # is what hangs exit; only the exit guard's early close releases it.
        bus.session.declare_subscriber("lensd/raw/**", lambda sample: None)
        print("up", flush=True)
        """
    )
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=20
    )
    assert proc.returncode == 0, proc.stderr
    assert "up" in proc.stdout
    assert "bus was not closed" in proc.stdout  # structlog's default output, unconfigured
    assert time.monotonic() - t0 < 10


# --- the watch and status clients, end to end -----------------------------------------------


def _parse(argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def test_watch_json_streams_latest_then_live_messages(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    daemon.liveliness_token()
    pub = daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    st = daemon.publisher(P.KEY_STATUS, P.SCHEMA_STATUS)
    pub.put(place(0))
    st.put(status())
    stop = threading.Event()

    def keep_publishing() -> None:
        i = 1
        while not stop.is_set() and i < 200:
            pub.put(place(i))
            i += 1
            time.sleep(0.02)

    t = threading.Thread(target=keep_publishing, daemon=True)
    t.start()
    out, err = io.StringIO(), io.StringIO()
    args = _parse(["watch", "r1", "--connect", ep, "--json", "--count", "6", "--duration", "8"])
    try:
        rc = args.func(args, out=out, err=err)
    finally:
        stop.set()
        t.join()
    assert rc == 0, err.getvalue()
    lines = [json.loads(line) for line in out.getvalue().splitlines()]
    assert len(lines) == 6  # issue 19: --count 6 printed 7 lines (the liveliness line was extra)
    msgs = [m for m in lines if "schema" in m]
    assert len(msgs) == 5
    keys = {m["key"] for m in msgs}
    assert {"lensd/r1/place", "lensd/r1/status"} <= keys
    places = [m["seq"] for m in msgs if m["key"] == "lensd/r1/place"]
    assert places == sorted(places) and len(set(places)) == len(places)
    assert {"key": "lensd/r1/alive", "alive": True} in lines


def test_watch_table_mode_runs_for_a_duration(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    daemon.publisher(P.KEY_PLACE, P.SCHEMA_PLACE).put(place(3))
    out, err = io.StringIO(), io.StringIO()
    args = _parse(["watch", "--connect", ep, "--duration", "0.5"])
    assert args.func(args, out=out, err=err) == 0, err.getvalue()
    text = out.getvalue()
    assert "\x1b[" not in text  # not a terminal: plain lines
    assert "ROBOT" in text and "r1" in text and "3 p3" in text


def test_status_once_and_no_reply_exit_code(buses: Buses) -> None:
    daemon, ep = buses.listener("r1")
    daemon.publisher(P.KEY_STATUS, P.SCHEMA_STATUS).put(status())
    out, err = io.StringIO(), io.StringIO()
    args = _parse(["status", "r1", "--connect", ep, "--timeout", "2"])
    assert args.func(args, out=out, err=err) == 0, err.getvalue()
    assert "state      running" in out.getvalue()
    out = io.StringIO()
    args = _parse(["status", "r1", "--connect", ep, "--json"])
    assert args.func(args, out=out, err=err) == 0
    assert json.loads(out.getvalue())["schema"] == P.SCHEMA_STATUS
    args = _parse(["status", "r9", "--connect", ep, "--timeout", "0.5"])
    err = io.StringIO()
    assert args.func(args, out=io.StringIO(), err=err) == 69  # issue 19: one rule, daemon not reachable = 69
    assert "no status from r9" in err.getvalue()
    dead = f"tcp/127.0.0.1:{_free_port()}"
    args = _parse(["status", "r1", "--connect", dead, "--timeout", "0.5"])
    err = io.StringIO()
    assert args.func(args, out=io.StringIO(), err=err) == 69
    assert "cannot reach" in err.getvalue()
    with pytest.raises(SystemExit) as e:  # a malformed endpoint: a usage error, 2, for every client
        _parse(["status", "r1", "--connect", "127.0.0.1:7447"])
    assert e.value.code == 2


def test_a_message_that_cannot_be_encoded_leaves_a_seq_gap_and_is_counted(buses: Buses) -> None:
    """issue 19: a publish that fails must show as a seq gap or a counted drop, never as silence."""
    bus, _ = buses.listener("r1")
    pub = bus.publisher(P.KEY_PLACE, P.SCHEMA_PLACE)
    assert pub.put(place(0))["seq"] == 0
    with pytest.raises(P.ProtocolError, match="UTF-8"):
        pub.put(place(1, name="\ud800"))
    assert pub.put(place(2))["seq"] == 2  # seq 1 was spent: a subscriber sees the gap
    assert bus.stats.as_dict()["publish_errors"] == 1
