"""Message schemas: builders, the validating decoder, and the watch client's rendering."""
from __future__ import annotations

import json
import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lensd.bus import protocol as P
from lensd.cli import watch as W


def stamped(body: dict[str, Any], schema: str, seq: int = 0) -> dict[str, Any]:
    return P.stamp(body, schema, "r1", seq, wall=1_700_000_000.5, mono=123.25)


def place_body(**kw: Any) -> dict[str, Any]:
    base: dict[str, Any] = dict(
        bin=17, bin_start_us=17_000_000, bin_end_us=18_000_000, status="ok", place=42, name="corridor-3",
        position=(12.5, -3.0), score=0.912, margin=0.134, top_k=[(42, 0.912), (41, 0.778)],
        warmup=False, bins_seen=17, sequence_length=4, spikes=311, map_id="9f2c01ab",
    )
    base.update(kw)
    return P.place_body(**base)


def status_body(**kw: Any) -> dict[str, Any]:
    base: dict[str, Any] = dict(
        state="running",
        device={"backend": "sim", "name": "synthetic", "detail": "seed 0, 1.0x"},
        map=P.map_summary(map_id="9f2c01ab", places=120, shape=(49, 200, 120), source="/var/lib/lensd/maps/a.lensmap"),
        rates={"bins_per_s": 1.0, "input_events_per_s": 18250.0, "output_spikes_per_s": 305.0},
        counters={"bins": 3600, "estimates": 3550, "no_estimates": 50, "maps_loaded": 1, "maps_rejected": 0, "errors": 0},
        last_error=None,
        uptime_s=3605.2,
        version="0.1.0",
    )
    base.update(kw)
    return P.status_body(**base)


BODIES = {
    P.SCHEMA_PLACE: place_body(),
    P.SCHEMA_POSE: P.pose_body(
        status="tracking", position=(12.4, -3.1), velocity=(0.8, 0.0),
        covariance=[[0.25, 0.0], [0.0, 0.25]], place=42.3, map_id="9f2c01ab",
    ),
    P.SCHEMA_POWER: P.power_body(
        tracks={"io": 0.00021, "ram": 0.00035, "logic": 0.00042, "vddd": 0.0003, "vdda": 0.0001},
        source="model", period_s=1.0,
    ),
    P.SCHEMA_STATUS: status_body(),
    P.SCHEMA_MAP: P.map_event_body(event="loaded", map_id="9f2c01ab", origin="/var/lib/lensd/maps/a.lensmap", swap_ms=3.2),
    P.SCHEMA_MAPINFO: P.map_summary(map_id="9f2c01ab", places=120, shape=(49, 200, 120), source="demo"),
    P.SCHEMA_ERROR: P.error_body("rejected", "remote load disabled", "lensd/r1/map/load"),
}


# --- round trips ------------------------------------------------------------------


@pytest.mark.parametrize("schema", sorted(BODIES))
def test_every_schema_round_trips(schema: str) -> None:
    msg = stamped(BODIES[schema], schema, seq=5)
    data = P.encode(msg)
    out = P.decode(data, schema)
    assert out == msg
    assert out["schema"] == schema and out["robot_id"] == "r1" and out["seq"] == 5
    assert out["stamp"] == 1_700_000_000.5 and out["mono"] == 123.25
    assert len(data) < 2048


def test_encoding_strings_and_keys() -> None:
    assert P.encoding_for(P.SCHEMA_PLACE) == "application/msgpack;lensd.place/1"
    assert P.schema_from_encoding("application/msgpack;lensd.status/1") == "lensd.status/1"
    assert P.schema_from_encoding("application/json") is None
    assert P.key("lensd", "r1", P.KEY_MAP_EVENT) == "lensd/r1/map/event"
    assert P.parse_key("lensd", "lensd/r1/map/event") == ("r1", "map/event")
    assert P.parse_key("lensd", "other/r1/place") is None
    assert P.parse_key("lensd", "lensd/r1") is None


def test_map_query_parameters() -> None:
    assert P.wants_map_bytes({"format": "bytes"}) and P.wants_map_bytes({"bytes": "1"}) and P.wants_map_bytes({"bytes": ""})
    assert not P.wants_map_bytes({}) and not P.wants_map_bytes({"bytes": "0"}) and not P.wants_map_bytes({"format": "summary"})


def test_power_total_defaults_to_the_sum_and_pose_covariance_is_flattened() -> None:
    p = BODIES[P.SCHEMA_POWER]
    assert p["total_w"] == pytest.approx(sum(p["tracks"].values()))
    assert BODIES[P.SCHEMA_POSE]["covariance"] == [0.25, 0.0, 0.0, 0.25]
    four = P.pose_body(status="tracking", position=(0, 0), velocity=(0, 0), covariance=np.eye(4), place=1.0)
    assert len(four["covariance"]) == 16


def test_numpy_values_become_plain() -> None:
    body = place_body(place=np.int64(3), score=np.float32(0.5), spikes=np.uint16(9), top_k=np.array([[3, 0.5], [1, 0.25]]))
    msg = P.decode(P.encode(stamped(body, P.SCHEMA_PLACE)))
    assert msg["place"] == 3 and msg["top_k"] == [[3, 0.5], [1, 0.25]] and msg["spikes"] == 9


def test_no_estimate_and_warming_up_messages() -> None:
    body = place_body(status="no_estimate", place=None, name=None, position=None, score=None, margin=None, top_k=[], spikes=2)
    assert P.decode(P.encode(stamped(body, P.SCHEMA_PLACE)))["place"] is None
    body = place_body(status="warming_up", warmup=True, bins_seen=2, place=None, name=None, position=None, score=None, margin=None, top_k=[])
    assert P.decode(P.encode(stamped(body, P.SCHEMA_PLACE)))["warmup"] is True


def test_extra_fields_are_kept_for_forward_compatibility() -> None:
    msg = stamped(place_body(), P.SCHEMA_PLACE)
    msg["future_field"] = {"x": 1}
    assert P.decode(msg_bytes(msg))["future_field"] == {"x": 1}


def msg_bytes(msg: Any) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


# --- what decode refuses ------------------------------------------------------------------


def _place_msg() -> dict[str, Any]:
    return stamped(place_body(), P.SCHEMA_PLACE)


def _without(field: str) -> dict[str, Any]:
    m = _place_msg()
    del m[field]
    return m


def _with(**kw: Any) -> dict[str, Any]:
    m = _place_msg()
    m.update(kw)
    return m


@pytest.mark.parametrize(
    ("payload", "reason", "field"),
    [
        (b"", P.NOT_MSGPACK, None),
        (b"\xc1", P.NOT_MSGPACK, None),  # a never-used msgpack byte
        (msg_bytes(_place_msg())[:-3], P.NOT_MSGPACK, None),  # truncated
        (msg_bytes(_place_msg()) + b"\x00", P.NOT_MSGPACK, None),  # trailing data
        (msg_bytes([1, 2, 3]), P.NOT_MAP, None),
        (msg_bytes("place"), P.NOT_MAP, None),
        (msg_bytes({1: 2}), P.BAD_TYPE, None),
        (msg_bytes(_without("schema")), P.MISSING_FIELD, "schema"),
        (msg_bytes(_without("seq")), P.MISSING_FIELD, "seq"),
        (msg_bytes(_without("top_k")), P.MISSING_FIELD, "top_k"),
        (msg_bytes(_with(seq=True)), P.BAD_TYPE, "seq"),
        (msg_bytes(_with(seq=-1)), P.BAD_VALUE, "seq"),
        (msg_bytes(_with(stamp="now")), P.BAD_TYPE, "stamp"),
        (msg_bytes(_with(status="great")), P.BAD_VALUE, "status"),
        (msg_bytes(_with(position=[1.0])), P.BAD_VALUE, "position"),
        (msg_bytes(_with(top_k=[[1, "x"]])), P.BAD_TYPE, "top_k[0][1]"),
        (msg_bytes(_with(top_k=[[1]])), P.BAD_TYPE, "top_k[0]"),
        (msg_bytes(_with(warmup=1)), P.BAD_TYPE, "warmup"),
        (msg_bytes(_with(schema="lensd.place/2")), P.UNKNOWN_SCHEMA, "schema"),
        (msg_bytes(_with(schema="nobody.else/1")), P.UNKNOWN_SCHEMA, "schema"),
        (b"\x00" * (P.MAX_MESSAGE_BYTES + 1), P.TOO_LARGE, None),
    ],
)
def test_decode_says_what_is_wrong(payload: bytes, reason: str, field: str | None) -> None:
    with pytest.raises(P.ProtocolError) as ei:
        P.decode(payload)
    assert ei.value.reason == reason, str(ei.value)
    assert ei.value.field == field


def test_expected_schema_and_nested_fields() -> None:
    data = P.encode(stamped(BODIES[P.SCHEMA_POWER], P.SCHEMA_POWER))
    with pytest.raises(P.ProtocolError) as ei:
        P.decode(data, P.SCHEMA_PLACE)
    assert ei.value.reason == P.SCHEMA_MISMATCH
    st_msg = stamped(status_body(), P.SCHEMA_STATUS)
    st_msg["counters"] = dict(st_msg["counters"], errors="many")
    with pytest.raises(P.ProtocolError) as ei:
        P.decode(msg_bytes(st_msg))
    assert ei.value.field == "counters.errors"
    pw = stamped(BODIES[P.SCHEMA_POWER], P.SCHEMA_POWER)
    pw["source"] = "guess"
    with pytest.raises(P.ProtocolError, match="replay:<file>"):
        P.decode(msg_bytes(pw))
    pw["source"] = "replay:trace.npy"
    assert P.decode(msg_bytes(pw))["source"] == "replay:trace.npy"
    assert "newer" not in str(ei.value)


def test_unknown_version_hint_names_the_known_one() -> None:
    with pytest.raises(P.ProtocolError, match="understands lensd.place/1"):
        P.decode(msg_bytes(_with(schema="lensd.place/2")))


def test_builders_and_encode_refuse_bad_bodies() -> None:
    with pytest.raises(P.ProtocolError):
        place_body(status="maybe")
    with pytest.raises(P.ProtocolError):
        P.encode({"schema": P.SCHEMA_PLACE})
    with pytest.raises(P.ProtocolError, match="too_large"):
        P.encode(stamped(place_body(name="x" * (P.MAX_MESSAGE_BYTES + 10)), P.SCHEMA_PLACE))


def test_ints_are_accepted_for_floats_but_bools_are_not() -> None:
    m = _with(score=1, stamp=1_700_000_000)
    assert P.decode(msg_bytes(m))["score"] == 1
    with pytest.raises(P.ProtocolError):
        P.decode(msg_bytes(_with(score=True)))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_decode_never_raises_anything_else_on_random_bytes(data: bytes) -> None:
    try:
        P.decode(data)
    except P.ProtocolError:
        pass


_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8) | st.binary(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(BODIES)), st.text(max_size=12), _values)
def test_decode_never_raises_anything_else_on_mutated_messages(schema: str, field: str, value: Any) -> None:
    msg = stamped(BODIES[schema], schema)
    target = field if field else next(iter(msg))
    msg[target] = value
    try:
        out = P.decode(msg_bytes(msg))
    except P.ProtocolError:
        return
    assert isinstance(out, dict)


# --- the watch client's rendering, on fake messages -------------------------------------------


def _state() -> W.WatchState:
    s = W.WatchState()
    s.on_message("lensd/r1/place", stamped(place_body(), P.SCHEMA_PLACE), now=100.0)
    s.on_message("lensd/r1/pose", stamped(BODIES[P.SCHEMA_POSE], P.SCHEMA_POSE), now=100.0)
    s.on_message("lensd/r1/power", stamped(BODIES[P.SCHEMA_POWER], P.SCHEMA_POWER), now=100.0)
    s.on_message("lensd/r1/status", stamped(status_body(), P.SCHEMA_STATUS), now=99.0)
    s.on_liveliness("lensd/r1/alive", True, now=99.0)
    warm = place_body(status="warming_up", warmup=True, bins_seen=2, place=None, name=None, position=None, score=None, margin=None, top_k=[])
    s.on_message("lensd/r2/place", P.stamp(warm, P.SCHEMA_PLACE, "r2", 0), now=90.0)
    s.on_liveliness("lensd/r2/alive", False, now=95.0)
    return s


def test_table_has_one_row_per_robot() -> None:
    lines = W.render_table(_state(), now=101.5, title="t")
    assert lines[0] == "t"
    assert lines[1].split()[:3] == ["ROBOT", "ALIVE", "STATE"]
    r1 = next(line for line in lines if line.startswith("r1"))
    r2 = next(line for line in lines if line.startswith("r2"))
    assert "yes" in r1 and "running" in r1 and "42 corridor-3" in r1
    # score and margin: each under its own labelled header
    assert r1[lines[1].index("SCORE"):].startswith("0.912") and r1[lines[1].index("MARGIN"):].startswith("0.134")
    assert "12.4,-3.1" in r1 and "1.38" in r1 and "9f2c01ab" in r1 and "1.5s" in r1
    assert "GONE" in r2 and "warming 2/4" in r2 and "12s" in r2
    assert lines[-1] == "2 robots, 5 messages"
    # columns line up
    assert r1.index("yes") == lines[1].index("ALIVE") == r2.index("GONE")


def test_table_when_nothing_seen_and_with_bad_messages() -> None:
    s = W.WatchState()
    assert "(no robot seen yet)" in W.render_table(s, now=0.0)
    s.on_bad("lensd/r3/place")
    lines = W.render_table(s, now=0.0)
    assert lines[-1].endswith("1 bad")
    assert any(line.startswith("r3") and "?" in line for line in lines)


def test_state_ignores_duplicates_and_ages_query_replies_by_their_stamp() -> None:
    s = W.WatchState()
    msg = stamped(place_body(), P.SCHEMA_PLACE)
    assert s.on_message("lensd/r1/place", msg, now=10.0, wall_now=msg["stamp"] + 30.0, from_query=True)
    assert s.robots["r1"].seen == pytest.approx(-20.0)  # 30 s old when we asked
    assert not s.on_message("lensd/r1/place", msg, now=10.5)  # the same one again, via the subscription
    assert s.messages == 1


def test_state_drops_the_older_copy_where_the_query_and_the_subscription_overlap() -> None:
    """On a slow client the reply to the initial query can arrive after newer live samples
    (seen on aarch64 under emulation: watch --json printed seq 14, 15, 14, 16), or a live
    sample after a newer reply; a restarted daemon (seq from 0, newer stamps) still shows."""
    def msg(seq: int, stamp: float) -> dict:
        return dict(stamped(place_body(), P.SCHEMA_PLACE), seq=seq, stamp=stamp)

    s = W.WatchState()
    assert s.on_message("lensd/r1/place", msg(14, 100.0), now=1.0)
    assert s.on_message("lensd/r1/place", msg(15, 100.1), now=1.1)
    assert not s.on_message("lensd/r1/place", msg(14, 100.0), now=1.2, from_query=True)  # the late reply
    assert s.robots["r1"].place["seq"] == 15
    assert s.on_message("lensd/r1/place", msg(16, 100.2), now=1.3)
    assert s.on_message("lensd/r1/place", msg(0, 300.0), now=1.4)  # restarted
    t = W.WatchState()
    assert t.on_message("lensd/r1/place", msg(16, 100.2), now=1.0, from_query=True)
    assert not t.on_message("lensd/r1/place", msg(15, 100.1), now=1.1)  # older than the reply shown
    assert t.on_message("lensd/r1/place", msg(17, 100.3), now=1.2)
    assert s.messages == 4 and t.messages == 2


def test_cell_texts() -> None:
    assert W.place_text(place_body(status="no_estimate", place=None, name=None, position=None, score=None, margin=None, top_k=[], spikes=3)) == "none (3 spikes)"
    assert W.place_text(place_body(name=None)) == "42"
    assert W.score_text(None) == "-" and W.power_text(None) == "-"
    assert W.pose_text({"status": "lost"}) == "lost"
    assert W._fmt_age(5000) == "83m" and W._fmt_age(0.04) == "0.0s"


def test_json_line_is_strict_json_with_the_key_first() -> None:
    msg = stamped(place_body(score=float("nan"), margin=math.inf), P.SCHEMA_PLACE)
    line = W.json_line("lensd/r1/place", msg)
    assert "\n" not in line and "NaN" not in line and "Infinity" not in line
    obj = json.loads(line)
    assert next(iter(obj)) == "key" and obj["key"] == "lensd/r1/place"
    assert obj["score"] is None and obj["place"] == 42 and obj["top_k"] == [[42, 0.912], [41, 0.778]]


def test_status_report() -> None:
    text = "\n".join(W.render_status(stamped(status_body(), P.SCHEMA_STATUS)))
    assert "state      running (up 60m)" in text
    assert "9f2c01ab: 120 places, 49x200x120" in text
    assert "18250 events/s" in text and "errors 0" in text and "last error -" in text
    text = "\n".join(W.render_status(stamped(status_body(map=None, last_error="usb gone"), P.SCHEMA_STATUS)))
    assert "map        none" in text and "usb gone" in text


# ----- the document's examples are what the decoder accepts -----------------------------------

def _doc_examples():
    import json
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    out = []
    for block in re.findall(r"```\n(.*?)```", text, flags=re.S):
        for chunk in re.split(r"\n\s*\n", block.strip()):
            if chunk.lstrip().startswith("{") and '"schema"' in chunk and "..." not in chunk:
                out.append(json.loads(chunk))
    return out


def test_every_full_example_in_the_protocol_document_decodes():
    import msgpack

    examples = _doc_examples()
    assert len(examples) >= 5  # place, power, status, mapinfo, error at least
    for msg in examples:
        decoded = P.decode(msgpack.packb(msg, use_bin_type=True), msg["schema"])
        assert decoded["schema"] == msg["schema"]


def test_a_lone_surrogate_in_any_string_field_is_refused_before_it_is_sent() -> None:
    """issue 19: msgpack refuses a lone surrogate only when packing; validation says so first."""
    msg = P.stamp(P.map_event_body(event="loaded", origin="remote", map_id="m\ud800"), P.SCHEMA_MAP, "r1", 0)
    with pytest.raises(P.ProtocolError) as e:
        P.validate(msg)
    assert e.value.field == "map_id" and "UTF-8" in str(e.value)
    nested = P.stamp(P.map_event_body(event="loaded", origin="remote", map_id="m", note={"n\udcff": 1}),
                     P.SCHEMA_MAP, "r1", 0)
    with pytest.raises(P.ProtocolError, match="UTF-8"):
        P.encode(nested)
