"""Command line of teach and repeat: ``lensd record``, ``train --events``, ``eval --events``,
``map extend`` and the ``lensd teach`` client of a daemon's ``map/teach``."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from lensd.cli.common import (
    Progress,
    add_client_arguments,
    add_config_argument,
    add_connect_argument,
    atlas_path,
    command,
    int_at_least,
    out_file,
    save_output,
    unavailable,
)
from lensd.core.experiences import n_places
from lensd.errors import EX_FAILURE, EX_USAGE, UsageError
from lensd.ros import positions as rospositions
from lensd.teach import route


def _progress(a):
    return Progress(None if not getattr(a, "quiet", False) else False)


def _track(a, events, origin=None):
    """``--positions`` on the device clock of the recording ``events`` (``--positions-clock``)."""
    from lensd.teach.build import read_positions

    bag = getattr(a, "positions_bag", None)
    if bag:
        from lensd.ros.bag import read_positions_bag, summary_text

        if a.positions:
            raise UsageError("give --positions CSV or --positions-bag BAG, not both")
        if not getattr(a, "positions_topic", None):
            raise UsageError("--positions-bag needs --positions-topic TOPIC (e.g. /odom)")
        track, summary = read_positions_bag(bag, a.positions_topic, origin=origin, recording=events,
                                            stamp=a.positions_stamp)
        print(summary_text(summary) + " (wall clock, converted with the recording's anchor)", file=sys.stderr)
        return track
    if getattr(a, "positions_topic", None):
        raise UsageError("--positions-topic goes with --positions-bag BAG")
    if not a.positions:
        return None
    return read_positions(a.positions, origin=origin, recording=events, clock=a.positions_clock)


def _positions_beside(a) -> None:
    """No --positions: use FILE.positions.csv beside the --events recording when there is one
    (``lensd record --positions-topic`` writes it, on the device clock), and say so."""
    from lensd.ros.positions import beside_path

    if (getattr(a, "positions", None) or getattr(a, "positions_bag", None) or not getattr(a, "events", None)
            or getattr(a, "ground_truth", None)):
        return
    p = beside_path(a.events)
    if p.is_file():
        a.positions = str(p)
        print(f"positions: {p} (beside the recording)", file=sys.stderr)


def _spacing(a) -> dict:
    if a.place_every is not None and a.place_every_m is not None:
        raise UsageError("give --place-every SECONDS or --place-every-m METRES, not both")
    from lensd.teach.route import spacing_problem

    for name, v, kw in (("--place-every", a.place_every, "every_s"), ("--place-every-m", a.place_every_m, "every_m")):
        problem = spacing_problem(**{kw: v}) if v is not None else None
        if problem:
            raise UsageError(f"{name}: {problem}")
    return {"every_s": a.place_every, "every_m": a.place_every_m}


def _hot(v: str):
    if v in ("auto", "off"):
        return v
    try:
        return float(v)
    except ValueError:
        raise UsageError(f"--hot-pixel-hz must be a number, 'auto' or 'off', got {v!r}") from None


# --- record ---------------------------------------------------------------------------------

def cmd_record(a) -> int:
    """Stream the device's sensor events to an appendable .npy until --seconds of device
    time have passed, the source ends, or Ctrl-C; with --positions-topic, the robot's ROS 2
    positions beside it on the device clock (lensd/rospositions.py)."""
    from lensd.cli.common import Progress
    from lensd.config import load_config
    from lensd.devices import open_device
    from lensd.io import mapfile
    from lensd.io.recording import EventRecorder, RecordingMonitor, write_sidecar

    overrides = {k: v for k, v in (("device.backend", a.device), ("device.sim.source", a.source),
                                   ("device.sim.path", a.source_path), ("device.sim.speed", a.speed)) if v is not None}
    cfg = load_config(a.config, overrides)
    beside = rospositions.beside_path(a.out)
    if not a.append and beside.exists():
        beside.unlink()  # a new recording: positions of an earlier one must not be picked up with it
        print(f"removed {beside} (an earlier recording's positions)", file=sys.stderr)
    dev = open_device(cfg)
    n0 = 0
    pos = None
    bus = None
    summary = None
    stopped = None
    try:
        if a.map:
            dev.load_map(mapfile.load(a.map))
        rec = EventRecorder(a.out, append=a.append)
        n0 = rec.count
        # --append to a recording whose device clock has since restarted (the software Speck's
        # starts at 0 each time): device time continues from the next whole second after the
        # recording's end, for the events, the sidecar's anchor and the positions alike
        now = getattr(dev, "now_us", None)
        shift = _append_shift(rec.t_last, int(now())) if a.append and callable(now) else 0
        if shift:
            print(f"appending: the device clock restarted, so its time continues at {(rec.t_last + 1) / 1e6:.1f} s "
                  f"of the recording (+{shift / 1e6:g} s)", file=sys.stderr)
        timed = _Shifted(dev, shift)
        clock = rospositions.LiveClock(dev.clock_rate)
        rospositions.observe_device(clock, timed)
        if getattr(a, "positions_topic", None):
            bus, pos = _positions_recorder(a, cfg, clock, beside)
        info = dev.info()
        floor_mb = cfg.recording.min_free_mb if a.min_free_mb is None else a.min_free_mb
        monitor = RecordingMonitor(rec, int(floor_mb * 1e6), every_s=cfg.recording.progress_period_s)
        progress = Progress()
        try:
            dev.set_event_tap(rec if not shift else timed.tap(rec))
            start = None
            end = None
            while True:
                try:
                    _, mark = dev.read(0.2)
                except KeyboardInterrupt:
                    break
                rospositions.observe_device(clock, timed, mark=mark + shift)
                if start is None:
                    start = mark
                    end = None if a.seconds is None else start + int(a.seconds * 1e6)
                snap = monitor.check()
                if snap is not None:
                    progress.status(snap.text())
                    if snap.stop:
                        stopped = snap.stop
                        break
                if (end is not None and mark >= end) or dev.finished:
                    break
        finally:
            dev.set_event_tap(None)
            rec.close()
            progress.done()
    finally:
        try:
            if pos is not None:
                summary = pos.close()
        finally:
            if bus is not None:
                bus.close()
            dev.close()
    # the recording's anchor: one (wall, device) pair read back to back (the first), and the
    # rate its clock kept to the last pair (the device's rate, unless a software Speck fell
    # behind its speed); none when no pair was read (the sidecar then has none rather than a
    # made-up one)
    anchor = clock.anchor(observed=True)
    extra = {"device": info} if summary is None else {"device": info, "positions": summary}
    if stopped:
        extra["stopped"] = stopped
    write_sidecar(a.out, events=rec.count, wall_time_s=None if anchor is None else anchor.wall_s,
                  device_t_us=None if anchor is None else anchor.device_us,
                  rate=clock.rate if anchor is None else anchor.rate, **extra)
    span = (rec.t_last or 0) / 1e6
    print(f"recorded {rec.count - n0} events (to {span:.1f} s device time, {rec.bytes / 1e6:.1f} MB) -> {a.out} "
          f"(appendable .npy; numpy.load and lensd read it)")
    if stopped:
        print(f"lensd: {stopped}", file=sys.stderr)
    if summary is not None:
        print(rospositions.summary_text(summary))
        if not summary["rows"]:
            print(f"lensd: no positions received on {summary['topic']} ({summary['key']}): check the topic, "
                  "[ros] flavour/distro/domain and --connect (lensd ros-echo uses the same settings)", file=sys.stderr)
    return 0


def _append_shift(t_last: int | None, now_us: int) -> int:
    """How far to move a device's times so they continue a recording that ends at
    ``t_last``: 0 when the device's clock is already past it, else from the device's
    current second to the next whole second after the recording (bins stay on seconds)."""
    if t_last is None or now_us > t_last:
        return 0
    return ((t_last // 1_000_000) + 1) * 1_000_000 - (now_us // 1_000_000) * 1_000_000


class _Shifted:
    """A device's clock moved by ``shift`` µs (``now_us``), and a tap that moves events so."""

    def __init__(self, dev, shift: int) -> None:
        self.dev, self.shift = dev, int(shift)

    def now_us(self) -> int:
        return int(self.dev.now_us()) + self.shift

    def tap(self, rec):
        def put(ev):
            moved = ev.copy()
            moved["t"] += self.shift
            rec(moved)
        return put


def _positions_recorder(a, cfg, clock, path):
    """The bus and the positions recorder of ``record --positions-topic``."""
    from lensd.bus.session import Bus
    from lensd.config import client_zenoh_from_file
    from lensd.ros import formats as ros

    kind = None if a.positions_type == "auto" else a.positions_type
    try:
        codec = ros.Codec(ros.load_typestore(cfg.ros.distro), cfg.ros.distro)
        rospositions.subscription(cfg.ros, a.positions_topic, kind)  # a bad topic or domain: before connecting
    except ros.RosError as e:
        raise UsageError(f"--positions-topic: {e}") from None
    bus = Bus.open(client_zenoh_from_file(a.config, tuple(a.connect or ())))
    try:
        pos = rospositions.PositionsRecorder(bus, cfg.ros, a.positions_topic, path, clock, kind=kind,
                                             stamp=a.positions_stamp, append=a.append, codec=codec)
    except BaseException:
        bus.close()
        raise
    print(f"positions: {pos.topic} on {pos.key} -> {path}", file=sys.stderr)
    return bus, pos


def save_matches(a, m, res, gt, tolerance: int, L: int) -> None:
    """``--matches FILE.csv``: one row per query and method (see lensd.maps.evaluate.match_rows)."""
    from lensd.cli.common import save_output
    from lensd.cli.text import printable
    from lensd.core import metrics
    from lensd.maps.evaluate import match_rows, matcher_kind, write_matches

    truth = metrics.tolerance_truth(gt, tolerance, a.tolerance_mode)
    offline = matcher_kind(m, a.matcher) == "offline"
    rows = [r for name, (_ev, seq, _al) in res.items()
            for r in match_rows(name, seq, gt, truth, L, offline=offline, gt_mode=a.gt_mode)]
    save_output("the matches", a.matches, lambda: write_matches(a.matches, rows))
    print(printable(f"matches: {len(rows)} rows -> {a.matches}"), file=sys.stderr)



# --- train --events -----------------------------------------------------------------------------

def cmd_train_events(a) -> int:
    _positions_beside(a)
    from lensd.core.chip import check_network_fit
    from lensd.core.network import TrainConfig
    from lensd.io import atlas as atlasfile
    from lensd.io import mapfile
    from lensd.teach import build as teach

    if a.features != "auto":
        try:
            if int(a.features) < 1:
                raise ValueError
        except ValueError:
            raise UsageError(f"--features must be 'auto' or an integer >= 1, got {a.features!r}") from None
    track = _track(a, a.events)
    cfg = TrainConfig(seed=a.seed, epochs_feat=a.epochs_feat, epochs_out=a.epochs_out)
    got, rep = teach.build_route(
        a.events, track=track, hot_pixel_hz=_hot(a.hot_pixel_hz), features=a.features, cfg=cfg,
        sequence_length=a.sequence_length, source_note=f"lensd train --events {Path(a.events).name}",
        model=getattr(a, "model", "stdp"), progress=_progress(a), segment_places=getattr(a, "segment_places", None),
        overlap=getattr(a, "overlap", None), **_spacing(a))
    what = f"every {rep['spacing']:g} {'m' if rep['place_kind'] == 'distance' else 's'}"
    drive = (f"{rep['seconds']:.1f} s of events ({rep['places']} places, one {what}"
             f"{', with positions' if track is not None else ''})")
    if isinstance(got, atlasfile.Atlas):
        out = atlas_path(a.out)
        if not getattr(a, "segment_places", None):
            print(f"{rep['places']} places do not fit on one Speck2f (at most {rep['segment_places']} for this map "
                  "kind): writing an atlas of segments", file=sys.stderr)
        save_output("the atlas", out, lambda: atlasfile.save(got, out))
        print(f"trained an atlas from {drive}: atlas {got.atlas_id}, {got.places} places in {len(got.segments)} "
              f"segments of at most {rep['segment_places']} (overlap {rep['overlap']}) -> {out}; every segment fits "
              "on Speck2f")
        return 0
    m = got
    mapfile.save(m, a.out)
    fit = check_network_fit(*m.shape, preprocessing=m.preprocessing)
    print(f"trained {m.shape[0]}-{m.shape[1]}-{m.shape[2]} from {drive} in {m.training['train_seconds']:.2f} s; "
          f"map {m.map_id} -> {a.out}; {'fits' if fit.fits else 'does NOT fit'} on Speck2f")
    return 0


# --- eval --events ----------------------------------------------------------------------------

def event_query(a, m, command: str = "eval"):
    """A query recording (``--events``) for map ``m``, as ``eval`` and ``map choose`` take it:
    ``(query bins' counts, ground truth, tolerance in places, what the tolerance was, the map's
    responses)`` — the ground truth from ``--ground-truth`` or from ``--positions`` (then the
    tolerance is ``--tolerance-m`` metres and 0 places), the responses the software Speck's on
    the events (chip numerics) or the float network's on the bins."""
    from lensd.io import dataset
    from lensd.maps import pipeline
    from lensd.teach import build as teach

    track = _track(a, a.events, origin=teach.map_origin(m))
    drive, q, qpos = teach.query_bins(m, a.events, track)
    if a.ground_truth:
        gt = dataset.load_ground_truth(a.ground_truth, len(q), n_places(m))
        tol, tol_note = a.tolerance, {"tolerance": a.tolerance}
    elif qpos is not None:
        gt, tol_m = teach.truth_from_positions(m, qpos, a.tolerance_m)
        tol, tol_note = 0, {"tolerance_m": round(tol_m, 3), "ground_truth": "positions"}
    else:
        raise UsageError(f"{command} --events needs --positions CSV (ground truth from positions) or --ground-truth GT.npy")
    resp = drive.chip_responses(m) if a.numerics == "chip" else pipeline.responses(m, q, "float")
    return q, gt, tol, tol_note, resp


def cmd_eval_events(a) -> int:
    _positions_beside(a)
    from lensd.io import mapfile
    from lensd.maps.evaluate import evaluate_all
    from lensd.teach import build as teach

    if getattr(a, "reference", None):
        raise UsageError("with --events the SAD references are the map's drive(s): --reference-events FILE, not --reference DIR")
    if a.reference_positions and not a.reference_events:
        raise UsageError("--reference-positions goes with --reference-events")
    m = mapfile.load(a.map)
    q, gt, tol, tol_note, resp = event_query(a, m)
    refs = None
    if a.reference_events:
        from lensd.teach.build import read_positions

        rtracks = [read_positions(p, origin=teach.map_origin(m), recording=r, clock=a.positions_clock)
                   for r, p in zip(a.reference_events, a.reference_positions or [])]
        refs = teach.reference_frames(m, a.reference_events, rtracks)
    L = a.sequence_length or m.sequence_length
    res = evaluate_all(m, q, gt, r_counts=refs, tolerance=tol, length=L, matcher=a.matcher, numerics=a.numerics,
                       tolerance_mode=a.tolerance_mode, responses=resp, gt_mode=getattr(a, "gt_mode", "tolerance"))
    if getattr(a, "matches", None):
        save_matches(a, m, res, gt, tol, L)
    head = (f"map {m.map_id} ({m.shape[0]}-{m.shape[1]}-{m.shape[2]}), {len(q)} query bins x {m.shape[2]} places, L={L}, "
            + (f"tolerance {tol_note['tolerance_m']:g} m (positions)" if "tolerance_m" in tol_note else
               f"tolerance ±{a.tolerance} ({a.tolerance_mode})") + f", {a.matcher} matcher, {a.numerics} numerics"
            + (" (software Speck on the events)" if a.numerics == "chip" else ""))
    extra = {**tol_note, "tolerance_mode": a.tolerance_mode, "sequence_length": L, "matcher": a.matcher,
             "numerics": a.numerics, "queries": len(q), "references": n_places(m)}
    if refs is None:
        known = teach.recording_names(m)
        extra["sad_absent"] = ("a map keeps no reference frames: SAD needs the drive(s) the map was made from, "
                               "--reference-events FILE" + (f" (this map names {', '.join(known)})" if known else ""))
    _print_evaluation(a, head, res, extra)
    return 0


def _print_evaluation(a, head, res, extra) -> None:
    """The eval table (on stderr with --json, so stdout is the JSON alone) and --json;
    ``extra["sad_absent"]`` says why there is no SAD row."""
    ns = (1, 5, 10, 15, 20, 25)
    table = sys.stderr if a.json else sys.stdout
    print(head, file=table)
    print(f"{'':6s}" + "".join(f"{'R@' + str(n):>8s}" for n in ns) + f"{'PR-AUC':>8s}{'R@100P':>8s}", file=table)
    for name, (ev, _, _) in res.items():
        print(f"{name.upper():6s}" + "".join(f"{ev.recall[n]:8.3f}" for n in ns) + f"{ev.pr_auc:8.3f}{ev.recall_at_100p:8.3f}",
              file=table)
    if "sad_absent" in extra:
        print(f"(no SAD row: {extra['sad_absent']})", file=table)
    if a.save_similarity:
        for name, (_, seq, _) in res.items():
            np.save(f"{a.save_similarity}.{name}.npy", seq)
    if a.json:
        obj = {name: ev.as_json() for name, (ev, _, _) in res.items()}
        obj.update(extra)
        print(json.dumps(obj))


# --- map extend ---------------------------------------------------------------------------------

def cmd_map_extend(a) -> int:
    _positions_beside(a)
    from lensd.io import atlas as atlasfile
    from lensd.io import mapfile
    from lensd.teach import build as teach

    try:
        with open(a.map, "rb") as f:
            is_atlas = atlasfile.is_atlas(f.read(8))
    except OSError:
        is_atlas = False  # mapfile.load says why it cannot be read
    if is_atlas:
        raise UsageError(f"{a.map} is an atlas: map extend extends a map (.lensmap); an atlas cannot be extended "
                         "yet (train the whole route anew: lensd train --events ... --segment-places N)")
    m = mapfile.load(a.map)
    track = _track(a, a.events, origin=teach.map_origin(m))
    t0 = time.perf_counter()
    earlier = a.earlier_events or ("auto" if not a.no_earlier else None)
    out, rep = teach.extend(m, a.events, track=track, earlier=earlier, progress=_progress(a),
                            experiences=a.experiences, revisit_m=a.revisit_m,
                            segment_places=getattr(a, "segment_places", None), overlap=getattr(a, "overlap", None),
                            atlas_when_full=True, **_spacing(a))
    dt = time.perf_counter() - t0
    from lensd.core import experiences
    from lensd.maps import pipeline

    if isinstance(out, atlasfile.Atlas):
        path = atlas_path(a.out)
        if not getattr(a, "segment_places", None):
            print(f"{n_places(m)} + {rep['new_places']} places do not fit on one Speck2f: writing an atlas of segments "
                  f"(at most {rep['segment_places']} places each)", file=sys.stderr)
        save_output("the atlas", path, lambda: atlasfile.save(out, path))
        same = rep["old_rows_unchanged"]
        print(f"extended map {m.map_id} ({n_places(m)} places) with {rep['new_places']} new places of the new drive "
              f"-> atlas {out.atlas_id}: {out.places} places in {len(out.segments)} segments of at most "
              f"{rep['segment_places']} (overlap {rep['overlap']}) in {dt:.2f} s; old neurons' weights "
              f"{'unchanged' if same else 'CHANGED'}; recalibrated on {rep['recalibrated_on']}, the segments' "
              f"place-layer totals {rep['segments_activity']}; every segment fits on Speck2f -> {path}")
    else:
        mapfile.save(out, a.out)
        same = pipeline.old_rows_unchanged(m, out)
        print(f"extended map {m.map_id} ({n_places(m)} places, {m.shape[2]} neurons) with "
              f"{rep['bins'] if 'bins' in rep else rep['places']} bins of the new drive: {rep['experiences']} experiences "
              f"of mapped places (by {rep['experiences_by']}), {rep['new_places']} new places -> {out.map_id} "
              f"({experiences.n_places(out)} places, {out.shape[0]}-{out.shape[1]}-{out.shape[2]}) in {dt:.2f} s; "
              f"old neurons' weights {'unchanged' if same else 'CHANGED'}; recalibrated on {rep['recalibrated_on']}; "
              f"fits on Speck2f -> {a.out}")
    if rep.get("experiences_note"):
        print(f"lensd: warning: {rep['experiences_note']}", file=sys.stderr)
    return 0 if same else EX_FAILURE


# --- teach client -------------------------------------------------------------------------------

def cmd_teach(a) -> int:
    """``lensd teach start|stop|status ROBOT``: a daemon's map/teach queryable."""
    from lensd.bus import protocol
    from lensd.bus.session import Bus
    from lensd.config import client_zenoh_from_file

    # the daemon answers within the time this command waits (its query's), or does nothing
    params = {"action": a.action, "timeout": f"{a.timeout:g}"}
    if a.action == "start":
        if a.extend:
            params["extend"] = "1"
        if a.place_every is not None:
            params["place_every"] = str(a.place_every)
        if a.place_every_m is not None:
            params["place_every_m"] = str(a.place_every_m)
        if a.no_load:
            params["load"] = "0"
        if a.name:
            params["name"] = a.name
        if getattr(a, "segment_places", None):
            params["segment_places"] = str(a.segment_places)
        if a.positions_topic:
            params.update(positions_topic=a.positions_topic, positions_type=a.positions_type,
                          positions_stamp=a.positions_stamp)
    payload = None
    if a.action == "stop" and a.positions:
        try:
            payload = Path(a.positions).read_bytes()
        except OSError as e:
            raise UsageError(f"--positions {a.positions}: cannot read ({e})") from None
        params["positions_clock"] = a.positions_clock
    # the daemon's default endpoint, no scouting; TLS and user/password from --config
    zc = client_zenoh_from_file(getattr(a, "config", None), tuple(a.connect or ()))
    key = protocol.key(zc.key_prefix, a.robot_id, protocol.KEY_MAP_TEACH)
    with Bus.open(zc) as bus:
        replies = bus.get(key, payload=payload, timeout=a.timeout, params=params)
        if not replies:
            return unavailable(bus, zc.key_prefix, a.robot_id, "teach", ", ".join(zc.connect) or "scouting")
        msg = _teach_reply(a, replies[0])
        t_end = time.monotonic() + a.wait
        while msg is not None and msg.get("state") == "building" and time.monotonic() < t_end:
            time.sleep(0.5)  # --wait: follow the build to its outcome
            replies = bus.get(key, timeout=a.timeout, params={"action": "status"})
            msg = _teach_reply(a, replies[0]) if replies else msg
    if msg is None:
        return EX_FAILURE
    if a.json:
        print(json.dumps(msg))
    else:
        from lensd.cli.watch import teach_text

        print(f"{a.robot_id}: teach {teach_text(msg)}" + "".join(
            f", {k} {msg[k]}" for k in ("positions", "places", "segments", "atlas_id", "map_id", "file")
            if msg.get(k) not in (None, "")))
    return EX_FAILURE if msg.get("state") == "failed" else 0


def _teach_reply(a, r):
    from lensd.bus import protocol

    if not r.ok:
        print(f"lensd: {a.robot_id} refused: {r.error_reason()}", file=sys.stderr)
        return None
    return r.decode(protocol.SCHEMA_TEACH)


# --- parsers ----------------------------------------------------------------------------------

_CLOCK_HELP = ("the clock of the positions' t column: device (seconds of the recording's device time), wall "
               "(unix seconds, as odometry, GPS and a ROS 2 bag exported to CSV log them; converted with the anchor "
               "in the recording's FILE.npy.json) or auto (wall when t is past 1e9 s, else device; the default)")


#: the choices the parsers offer are the ones the code knows (lensd.route, lensd.rospositions)
_POSITION_TYPES = ("auto", *rospositions.KINDS)
_STAMPS = rospositions.STAMP_SOURCES


def _add_clock(p) -> None:
    p.add_argument("--positions-clock", choices=route.CLOCKS, default="auto", help=_CLOCK_HELP)


def _add_bag(p) -> None:
    """``--positions-bag BAG --positions-topic TOPIC``: positions from a rosbag2 bag (lensd/ros/bag.py)."""
    p.add_argument("--positions-bag", metavar="BAG",
                   help="positions from a rosbag2 bag (directory or file; sqlite3 or mcap; needs lensd[ros]) instead "
                        "of --positions: Odometry, PoseStamped, PoseWithCovarianceStamped or NavSatFix on "
                        "--positions-topic, on the wall clock, converted with the recording's anchor")
    p.add_argument("--positions-topic", metavar="TOPIC", help="with --positions-bag: the topic (e.g. /odom)")
    p.add_argument("--positions-stamp", choices=("header", "bag"), default="header",
                   help="with --positions-bag: each message's header.stamp (default) or the bag's receive time "
                        "(for a bag recorded on sim time)")


def add_train_arguments(t) -> None:
    """``train --events`` options (the train parser is lensd.cli's)."""
    t.add_argument("--events", metavar="FILE", help="train from an event recording instead of frames")
    t.add_argument("--positions", metavar="CSV", help="t,x,y (or t,lat,lon) of the recording; places carry positions")
    _add_clock(t)
    _add_bag(t)
    t.add_argument("--place-every", type=float, metavar="SECONDS", help="time places (default 1 s)")
    t.add_argument("--place-every-m", type=float, metavar="METRES", help="one place every METRES of travel (needs --positions)")
    t.add_argument("--hot-pixel-hz", default="auto", metavar="HZ|auto|off",
                   help="mute pixels above this rate (auto: from the recording)")


def add_query_recording_arguments(p) -> None:
    """``--events QUERY`` with its positions (CSV or rosbag2 bag, their clock) and
    ``--tolerance-m``: a query recording and its ground truth, as ``eval`` and ``map choose``
    take them (:func:`event_query`)."""
    p.add_argument("--events", metavar="QUERY", help="a query event recording instead of frames")
    p.add_argument("--positions", metavar="CSV", help="the query's positions: ground truth from the map's place positions")
    _add_clock(p)
    _add_bag(p)
    p.add_argument("--tolerance-m", type=float, metavar="METRES",
                   help="with --positions: places within this distance are right (default 3 x the map's place spacing)")


def add_eval_arguments(e) -> None:
    add_query_recording_arguments(e)
    e.add_argument("--reference-events", action="append", metavar="FILE",
                   help="the drive(s) the map was made from, in order: their places' frames (the map's front end and "
                        "spacing) are the SAD baseline's references (a map keeps no frames of its own)")
    e.add_argument("--reference-positions", action="append", metavar="CSV",
                   help="positions of each --reference-events drive (needed for a map of distance places)")


def add_arguments(sub, map_sub) -> None:
    r = command(sub, "record", "record the device's DVS events to an appendable .npy",
                "Stream the device's sensor events (on a Speck the raw sensor monitor; in sim the source) to an "
                "appendable .npy that numpy.load and lensd read, in bounded memory, until --seconds of device time, "
                "the end of the source, or Ctrl-C. FILE.npy.json beside it anchors device time to wall time "
                "(for --positions-clock wall). "
                "With --positions-topic, the robot's odometry, pose or GPS (a ROS 2 topic, over zenoh, with the "
                "config's [ros] flavour, distro, domain and namespace) is written beside it as FILE.npy.positions.csv: "
                "t,x,y (or t,lat,lon) with t on the device clock, which train, eval and map extend --events FILE "
                "then use when --positions is not given.")
    r.add_argument("--out", required=True, metavar="FILE.npy", type=out_file,
                   help="the recording to write (its directory must exist)")
    r.add_argument("--seconds", type=float, help="device seconds to record (default: until the source ends or Ctrl-C)")
    r.add_argument("--append", action="store_true", help="continue an existing recording (same device clock)")
    r.add_argument("--min-free-mb", type=float, metavar="MB",
                   help="end the recording cleanly when the disk's free space falls below this (default: "
                        "recording.min_free_mb, 500); progress (events/s, bytes, free space, minutes left) is shown "
                        "on a terminal")
    add_config_argument(r, "its [device] section is used")
    r.add_argument("--device", choices=("auto", "sim", "speck"), help="device backend (device.backend)")
    r.add_argument("--source", choices=("synthetic", "events"), help="sim: event source (device.sim.source)")
    r.add_argument("--source-path", help="sim: the event file (device.sim.path)")
    r.add_argument("--speed", type=float, help="sim: times real time (device.sim.speed)")
    r.add_argument("--map", help="a map to run meanwhile (for devices that need one to stream)")
    r.add_argument("--positions-topic", metavar="TOPIC",
                   help="record this ROS 2 topic's positions beside the events (e.g. /odom, /gps/fix)")
    r.add_argument("--positions-type", default="auto", choices=_POSITION_TYPES,
                   help="nav_msgs/Odometry, geometry_msgs/PoseStamped, PoseWithCovarianceStamped or sensor_msgs/NavSatFix "
                        "(auto: from the rmw_zenoh key; the bridge flavour needs it given)")
    r.add_argument("--positions-stamp", default="header", choices=_STAMPS,
                   help="time of a position: its header.stamp (default; the robot's clock must agree with this host's) "
                        "or its arrival here")
    add_connect_argument(r, "with --positions-topic: the zenoh router or peer to reach the ROS graph through, "
                            "repeatable (default: the config's zenoh.connect, else tcp/127.0.0.1:7447)")
    r.set_defaults(func=cmd_record)

    x = command(map_sub, "extend", "add the places of a new drive to a map (old places kept bit-identical)",
                "Train output neurons for the places of a new drive and append them to MAP: the feature layer and "
                "every old place stay bit-identical; recalibrated (exactly when the drives MAP was made from are "
                "at hand). When the result does not fit on Speck2f (or with --segment-places) it is written as an "
                "atlas, MAP2.lensatlas: the extended map cut into overlapping segments that fit (a map with "
                "experiences is refused for that). An atlas cannot be extended.")
    x.add_argument("map", help="the map to extend")
    x.add_argument("--events", required=True, metavar="NEW", help="the new drive's event recording")
    x.add_argument("--positions", metavar="CSV", help="the new drive's positions (t,x,y or t,lat,lon)")
    _add_clock(x)
    _add_bag(x)
    x.add_argument("--place-every", type=float, metavar="SECONDS", help="time places (default: the map's spacing)")
    x.add_argument("--place-every-m", type=float, metavar="METRES", help="distance places (needs --positions)")
    x.add_argument("--out", required=True, metavar="MAP2", help="the extended map to write")
    x.add_argument("--earlier-events", action="append", metavar="FILE",
                   help="the drive(s) MAP was made from, for an exact recalibration (default: the recordings "
                        "the map names, if they are all still there)")
    x.add_argument("--no-earlier", action="store_true", help="estimate instead of reading earlier drives")
    x.add_argument("--experiences", choices=("auto", "off"), default="auto",
                   help="auto (default): bins that revisit mapped places (by position, else by localising with the "
                        "map's own matcher) become further experiences of those places, ids unchanged; bins beyond "
                        "the route new places. off: every bin a new place")
    x.add_argument("--revisit-m", type=float, metavar="METRES",
                   help="with positions: a bin within this distance of a mapped place revisits it "
                        "(default: the map's median place spacing)")
    x.add_argument("--segment-places", type=int_at_least(2), metavar="N",
                   help="write an atlas of segments of at most N places (MAP2.lensatlas); without it, an atlas only "
                        "when the extended map does not fit one chip (segments as large as fit)")
    x.add_argument("--overlap", type=int_at_least(1), metavar="PLACES",
                   help="places consecutive atlas segments share (default: 2 x sequence length + 2)")
    x.add_argument("--quiet", action="store_true", help="no progress bar")
    x.set_defaults(func=cmd_map_extend)

    c = command(sub, "teach", "teach a running daemon a route: start, stop (build and load), status, cancel",
                "A daemon's map/teach (map.allow_teach): start records what the device sees, stop builds the map in "
                "the background (the daemon keeps localising; a drive too long for one chip becomes an atlas, "
                "NAME.lensatlas), writes it into map.dir and loads it; status says "
                "where it is; cancel drops the recording. Exit 1 when the daemon refused or the teach failed.")
    c.add_argument("action", choices=("start", "stop", "status", "cancel"), help="what to do")
    c.add_argument("robot_id", help="the daemon's robot id")
    c.add_argument("--extend", action="store_true", help="start: extend the serving map instead of a new map")
    c.add_argument("--place-every", type=float, metavar="SECONDS", help="start: time places (default 1 s)")
    c.add_argument("--place-every-m", type=float, metavar="METRES", help="start: distance places (needs positions)")
    c.add_argument("--positions", metavar="CSV", help="stop: the drive's positions, sent with the request")
    c.add_argument("--positions-topic", metavar="TOPIC",
                   help="start: the daemon records this ROS 2 topic's positions (its [ros] settings) beside the "
                        "events and builds with them unless stop sends --positions")
    c.add_argument("--positions-type", default="auto", choices=_POSITION_TYPES,
                   help="start: the positions topic's message type (auto: from the rmw_zenoh key)")
    c.add_argument("--positions-stamp", default="header", choices=_STAMPS,
                   help="start: a position's time: its header.stamp or its arrival at the daemon")
    _add_clock(c)
    c.add_argument("--no-load", action="store_true", help="start: write the map but do not load it")
    c.add_argument("--name", help="start: file name of the new map in the map directory")
    c.add_argument("--segment-places", type=int_at_least(2), metavar="N",
                   help="start: build the new route as an atlas of segment maps of at most N places "
                        "(NAME.lensatlas); without it, an atlas only when the drive does not fit one chip")
    add_client_arguments(c, scout=False)
    c.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the reply")
    c.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="stop: follow the build until it is done or failed, at most SECONDS")
    c.add_argument("--json", action="store_true", help="print the reply as JSON")
    c.set_defaults(func=cmd_teach)


__all__ = ["EX_USAGE", "add_arguments", "add_eval_arguments", "add_train_arguments"]
