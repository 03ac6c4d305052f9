"""Positions from rosbag2 bags (lensd/ros/bag.py): bags written by rosbags itself, sqlite3
and mcap storage, the four position types, on the wall clock and then on a recording's
device clock through its sidecar anchor, as a wall-clock CSV is."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from test_rospositions import navsatfix_cdr, odometry_cdr, pose_cdr  # noqa: E402

from lensd.core.events import EVENT_DTYPE  # noqa: E402
from lensd.io.recording import EventRecorder, write_sidecar  # noqa: E402
from lensd.ros import bag as rosbag  # noqa: E402
from lensd.ros import formats as ros  # noqa: E402
from lensd.teach import build, route  # noqa: E402

WALL0 = 1_700_000_000.0  # unix s
STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}


@pytest.fixture(scope="module")
def codec() -> ros.Codec:
    return ros.Codec(ros.load_typestore("jazzy"), "jazzy")


def posecov_cdr(codec, stamp_ns, x, y):
    fields = {"position": (x, y, 0.0), "orientation": (0.0, 0.0, 0.0, 1.0), "covariance": [0.0] * 36,
              "stamp": ros.ros_time(stamp_ns)}
    return codec.pose_cdr(fields, "map")


MAKERS = {
    "nav_msgs/msg/Odometry": odometry_cdr,
    "geometry_msgs/msg/PoseStamped": pose_cdr,
    "geometry_msgs/msg/PoseWithCovarianceStamped": posecov_cdr,
    "sensor_msgs/msg/NavSatFix": navsatfix_cdr,
}


def write_bag(path, codec, storage, msgtype, topic="/odom", n=20, dt_s=0.5, stamp_offset_ns=0, extra_topic=True,
              header_zero=False):
    """n messages, header stamps WALL0 + i * dt_s, bag receive times 3 ms later; x = i, y = 2 i
    (NavSatFix: lat/lon moving ~1 m a step). Returns the stamps (ns)."""
    stamps = []
    with Writer(path, version=8, storage_plugin=STORAGES[storage]) as w:
        conn = w.add_connection(topic, msgtype, typestore=codec.ts)
        other = w.add_connection("/chatter", "std_msgs/msg/String", typestore=codec.ts) if extra_topic else None
        for i in range(n):
            st = int((WALL0 + i * dt_s) * 1e9) + stamp_offset_ns
            stamps.append(st)
            hdr = 0 if header_zero else st
            if msgtype == "sensor_msgs/msg/NavSatFix":
                raw = navsatfix_cdr(codec, hdr, -27.0 + i * 1e-5, 153.0, status=-1 if i == 3 else 0)
            else:
                raw = MAKERS[msgtype](codec, hdr, float(i), 2.0 * i)
            w.write(conn, st + 3_000_000, raw)
            if other is not None:
                s = codec.ts.types["std_msgs/msg/String"](data="hi")
                w.write(other, st + 1, bytes(codec.ts.serialize_cdr(s, "std_msgs/msg/String")))
    return stamps


def recording(tmp_path, seconds=30, rate=2.0, wall0=WALL0):
    """Events every 10 ms from device 0 to ``seconds`` s; anchor: wall WALL0 + 1 s is device 1 s,
    the device clock running ``rate`` x the wall clock (the sim at --speed 2)."""
    p = tmp_path / "rec.npy"
    ev = np.zeros(seconds * 100, dtype=EVENT_DTYPE)
    ev["t"] = np.arange(len(ev)) * 10_000
    with EventRecorder(p) as r:
        r.append(ev)
    write_sidecar(p, events=len(ev), wall_time_s=wall0 + 1.0, device_t_us=1_000_000, rate=rate)
    return p


@pytest.mark.parametrize("storage", sorted(STORAGES))
@pytest.mark.parametrize("msgtype", sorted(MAKERS))
def test_every_type_from_both_storages(tmp_path, codec, storage, msgtype):
    bag = tmp_path / "bag"
    stamps = write_bag(bag, codec, storage, msgtype)
    track, summary = rosbag.read_bag_positions(bag, "/odom")
    assert summary["type"] == msgtype and summary["topic"] == "/odom" and summary["messages"] == 20
    if msgtype == "sensor_msgs/msg/NavSatFix":
        assert summary["no_fix"] == 1 and len(track.t) == 19
        assert track.origin == (-27.0, 153.0)
        assert track.xy[1, 1] == pytest.approx(1.112, abs=0.01)  # 1e-5 degrees of latitude
        assert track.t[0] == stamps[0] // 1000
    else:
        np.testing.assert_array_equal(track.t, np.asarray(stamps) // 1000)
        np.testing.assert_allclose(track.xy, np.column_stack([np.arange(20.0), 2.0 * np.arange(20)]))


def test_onto_the_recordings_device_clock_like_a_wall_csv(tmp_path, codec):
    bag = tmp_path / "bag"
    stamps = write_bag(bag, codec, "mcap", "nav_msgs/msg/Odometry")
    rec = recording(tmp_path)
    track, _ = rosbag.read_positions_bag(bag, "odom", recording=rec)  # the leading / is optional
    expected = 1_000_000 + np.rint((np.asarray(stamps) // 1000 - int((WALL0 + 1.0) * 1e6)) * 2.0).astype(np.int64)
    np.testing.assert_array_equal(track.t, expected)
    # the same numbers as the CSV path with the same positions on the wall clock
    wall, _ = rosbag.read_bag_positions(bag, "/odom")
    csv = tmp_path / "wall.csv"
    csv.write_text(wall.to_csv())
    from_csv = build.read_positions(csv, recording=rec, clock="wall")
    np.testing.assert_array_equal(from_csv.t, track.t)
    # bag receive times instead of header stamps: 3 ms later on the wall, 6 ms on the device
    later, summary = rosbag.read_positions_bag(bag, "/odom", recording=rec, stamp="bag")
    np.testing.assert_array_equal(later.t - track.t, 6000)
    assert "bag stamps" in rosbag.summary_text(summary)


def test_refusals_name_the_bag_and_what_is_wrong(tmp_path, codec):
    bag = tmp_path / "bag"
    write_bag(bag, codec, "sqlite3", "nav_msgs/msg/Odometry")
    with pytest.raises(route.PositionsError, match=r"no topic /gps .*/chatter \(std_msgs/msg/String\), /odom"):
        rosbag.read_bag_positions(bag, "/gps")
    with pytest.raises(route.PositionsError, match="std_msgs/msg/String, not one of"):
        rosbag.read_bag_positions(bag, "/chatter")
    with pytest.raises(route.PositionsError, match="no such bag"):
        rosbag.read_bag_positions(tmp_path / "nope", "/odom")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "metadata.yaml").write_text("not: a bag\n")
    with pytest.raises(route.PositionsError, match="junk"):
        rosbag.read_bag_positions(junk, "/odom")
    # sim time: header stamps of a few seconds
    sim = tmp_path / "sim"
    write_bag(sim, codec, "sqlite3", "geometry_msgs/msg/PoseStamped", stamp_offset_ns=-int(WALL0 * 1e9) + 10**9)
    with pytest.raises(route.PositionsError, match="sim time.*--positions-stamp bag"):
        rosbag.read_bag_positions(sim, "/odom")
    # a recording the positions do not overlap (made a day later)
    rec = recording(tmp_path, seconds=1, wall0=WALL0 + 86400)
    with pytest.raises(route.PositionsError, match="do not overlap"):
        rosbag.read_positions_bag(bag, "/odom", recording=rec)


def test_unstamped_messages_take_the_bag_time(tmp_path, codec):
    bag = tmp_path / "bag"
    stamps = write_bag(bag, codec, "mcap", "geometry_msgs/msg/PoseStamped", header_zero=True, extra_topic=False)
    track, summary = rosbag.read_bag_positions(bag, "/odom")
    assert summary["unstamped"] == 20
    np.testing.assert_array_equal(track.t, (np.asarray(stamps) + 3_000_000) // 1000)


# --- the command line: train / eval / map extend --events with --positions-bag ------------------


def test_train_eval_extend_with_a_bag_give_what_the_device_csv_gives(tmp_path, codec, capsys):
    import json

    from lensd.cli import main as cli
    from lensd.io import mapfile, synth

    pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=12.0))
    wall0 = 1_750_000_000.0
    paths = {}
    for name, trav in (("ref", pair.reference), ("qry", pair.query)):
        rec = tmp_path / f"{name}.npy"
        with EventRecorder(rec) as r:
            r.append(trav.events)
        write_sidecar(rec, events=len(trav.events), wall_time_s=wall0, device_t_us=0, rate=1.0)
        track = route.parse_positions(synth.positions_csv(trav))
        (tmp_path / f"{name}.csv").write_text(track.to_csv())
        bag = tmp_path / f"{name}_bag"
        with Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as w:
            conn = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=codec.ts)
            for t_us, (x, y) in zip(track.t, track.xy):
                st = int(round(wall0 * 1e6 + t_us)) * 1000
                w.write(conn, st, odometry_cdr(codec, st, float(x), float(y)))
        paths[name] = (rec, tmp_path / f"{name}.csv", bag)
    (ref, ref_csv, ref_bag), (qry, qry_csv, qry_bag) = paths["ref"], paths["qry"]
    common = ["--place-every-m", "4", "--sequence-length", "3", "--quiet"]
    assert cli.main(["train", "--events", str(ref), "--positions", str(ref_csv), *common,
                     "--out", str(tmp_path / "csv.lensmap")]) == 0
    assert cli.main(["train", "--events", str(ref), "--positions-bag", str(ref_bag), "--positions-topic", "/odom",
                     *common, "--out", str(tmp_path / "bag.lensmap")]) == 0
    assert "positions: " in capsys.readouterr().err
    a, b = mapfile.load(tmp_path / "csv.lensmap"), mapfile.load(tmp_path / "bag.lensmap")
    assert a.shape == b.shape
    np.testing.assert_allclose([p.position for p in a.places], [p.position for p in b.places], atol=1e-3)
    out = {}
    for how, extra in (("csv", ["--positions", str(qry_csv)]),
                       ("bag", ["--positions-bag", str(qry_bag), "--positions-topic", "odom"])):
        assert cli.main(["eval", "--map", str(tmp_path / "csv.lensmap"), "--events", str(qry), *extra,
                         "--tolerance-m", "8", "--json"]) == 0
        out[how] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["csv"]["lens"] == out["bag"]["lens"]
    assert cli.main(["map", "extend", str(tmp_path / "csv.lensmap"), "--events", str(qry), "--positions-bag",
                     str(qry_bag), "--positions-topic", "/odom", "--place-every-m", "4", "--no-earlier", "--quiet",
                     "--out", str(tmp_path / "ext.lensmap")]) == 0
    capsys.readouterr()
    # usage errors
    assert cli.main(["train", "--events", str(ref), "--positions-bag", str(ref_bag), *common,
                     "--out", str(tmp_path / "x.lensmap")]) == 2
    assert "--positions-topic" in capsys.readouterr().err
    assert cli.main(["train", "--events", str(ref), "--positions-bag", str(ref_bag), "--positions", str(ref_csv),
                     "--positions-topic", "/odom", *common, "--out", str(tmp_path / "x.lensmap")]) == 2
    assert "not both" in capsys.readouterr().err
