"""The pose track (lensd.track) with arrays: filter maths, gating, states, routes, the publisher."""
from __future__ import annotations

import math

import numpy as np
import pytest

from lensd.bus import protocol
from lensd.config import Config, TrackConfig
from lensd.core import track
from lensd.errors import missing_package

pytest.importorskip("filterpy", reason="the pose track needs filterpy (pip install 'lensd[track]')")


def tracker(n=200, positions=None, loop=False, **settings) -> track.Tracker:
    route = track.Route.from_places(positions if positions is not None else [None] * n, loop=loop)
    return track.Tracker(route, track.TrackSettings(**settings))


def feed(tr: track.Tracker, estimates, margin=1.0, spikes=100, t0=0.0, bins=4):
    """One bin per second; an estimate of None is a bin without one."""
    out = []
    for i, p in enumerate(estimates):
        t = t0 + i + 1.0
        out.append(tr.update(t, None if p is None else int(p), score=1.0, margin=margin, spikes=spikes, bins=bins))
    return out


def test_one_scalar_measurement_equals_a_hand_written_kalman_update():
    """filterpy 2.0.0 does not reshape z when H is given: the track's update must still be
    the textbook one, and the state must stay a (2, 1) column."""
    tr = tracker(positions=None, process_noise=0.2)
    poses = feed(tr, [10, 11, 12])
    assert poses[-1].status == "tracking"
    x0 = tr.kf.x.copy()
    P0 = tr.kf.P.copy()
    pose = feed(tr, [14], t0=3.0, bins=1)[0]  # one bin later, a measurement 1 place ahead of the line
    assert pose.reason == "accepted"
    var = pose.measurement_sigma ** 2  # a right estimate's variance
    pi = tr.noise_model.inlier_probability(1.0, 1.0, 1)  # margin and spikes at their medians
    u = 1.0 / tr.route.length  # a wrong estimate: anywhere on the route

    def by_hand(x0, P0, z, shared):
        """Predict 1 s (constant velocity, white acceleration); the textbook update with a
        (1, 1) z; the covariance of that gain against a noise counted ``shared`` times
        (Joseph form); then the moment-matched mixture of right (beta) and wrong."""
        F = np.array([[1.0, 1.0], [0.0, 1.0]])
        q = tr.settings.process_noise * tr.route.spacing
        Q = q * q * np.array([[0.25, 0.5], [0.5, 1.0]])
        x, P = F @ x0, F @ P0 @ F.T + Q
        H = np.array([[1.0, 0.0]])
        S = (H @ P @ H.T)[0, 0] + var
        K = P @ H.T / S
        y = z - (H @ x)[0, 0]
        x_in = x + K * y
        I_KH = np.eye(2) - K @ H
        P_in = I_KH @ P @ I_KH.T + K @ K.T * var * shared
        like = math.exp(-0.5 * y * y / S) / math.sqrt(2 * math.pi * S)
        beta = pi * like / (pi * like + (1 - pi) * u)
        dx = x_in - x
        return x + beta * dx, beta * P_in + (1 - beta) * P + beta * (1 - beta) * dx @ dx.T, beta

    x, P, beta = by_hand(x0, P0, 14.0, 1.0)
    assert tr.kf.x.shape == (2, 1) and tr.kf.P.shape == (2, 2)
    np.testing.assert_allclose(tr.kf.x, x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tr.kf.P, P, rtol=1e-9, atol=1e-12)
    assert pose.s == pytest.approx(float(x[0, 0])) and pose.var_s == pytest.approx(float(P[0, 0]))
    assert pose.inlier_probability == pytest.approx(beta) and pi < beta < 1
    # an estimate over 4 bins: its noise counts 4**overlap times in the covariance
    x0, P0 = tr.kf.x.copy(), tr.kf.P.copy()
    pi = tr.noise_model.inlier_probability(1.0, 1.0, 4)
    pose = feed(tr, [15], t0=4.0, bins=4)[0]
    assert pose.reason == "accepted"
    x, P, _ = by_hand(x0, P0, 15.0, 4 ** tr.noise_model.overlap)
    np.testing.assert_allclose(tr.kf.x, x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tr.kf.P, P, rtol=1e-9, atol=1e-12)


def test_constant_velocity_with_aliased_jumps_is_tracked_through_them():
    rng = np.random.default_rng(0)
    n, v, bins = 400, 0.8, 120
    truth = 20.0 + v * np.arange(1, bins + 1)
    est = np.rint(truth + rng.normal(0, 0.7, bins)).astype(int)
    jumps = np.arange(10, bins, 7)
    for j in jumps:  # confident, far-away aliases: as sure of themselves as the right ones
        est[j] = (est[j] + rng.integers(40, n - 40)) % n
    tr = tracker(n)
    poses = feed(tr, est)
    start = next(i for i, p in enumerate(poses) if p.status == "tracking")
    assert start <= 5
    after = poses[start:]
    assert all(p.status == "tracking" for p in after)
    err = np.abs(np.array([p.place for p in after]) - truth[start:])
    assert err.max() < 2.5, err.max()
    for j in jumps:
        assert poses[j].reason == "gated" and poses[j].measured_place == est[j]
        assert poses[j].mahalanobis > tr.settings.gate_sigma
    raw_err = np.abs(est[start:] - truth[start:])
    assert np.percentile(err, 95) < np.percentile(raw_err, 95)
    assert abs(after[-1].v - v) <= 3 * math.sqrt(after[-1].cov_sv[3])  # within its own uncertainty
    # the reported uncertainty covers the truth
    sig = np.sqrt([p.var_s for p in after])
    assert np.mean(err <= 2 * sig) > 0.9


def test_no_estimates_for_lost_after_s_goes_lost_then_recovers():
    tr = tracker(300, lost_after_s=4.0)
    est = [10 + i for i in range(10)] + [None] * 12 + [100 + i for i in range(10)]
    poses = feed(tr, est)
    assert poses[9].status == "tracking"
    gap = poses[10:22]
    lost_at = next(i for i, p in enumerate(gap) if p.status == "lost")
    assert all(p.status == "tracking" for p in gap[:lost_at])
    assert lost_at == 4  # no accepted estimate for more than 4 s: the 5th empty bin
    assert all(p.status == "lost" and p.place is None and p.s is None for p in gap[lost_at:])
    assert gap[-1].since_fix_s == pytest.approx(12.0)
    back = poses[22:]
    assert back[0].status == "lost" and back[0].reason == "collecting"
    first = next(i for i, p in enumerate(back) if p.status == "tracking")
    assert back[first].reason == "initialised" and first == tr.settings.init_bins - 1
    assert back[-1].place == pytest.approx(109, abs=1.0)


def test_repeated_gating_goes_lost_and_a_new_consistent_run_restarts_it():
    """The robot was carried elsewhere: every estimate is far from the prediction."""
    tr = tracker(300, lost_after_s=3.0)
    poses = feed(tr, [10 + i for i in range(8)] + [200 + i for i in range(12)])
    assert poses[7].status == "tracking"
    assert [p.reason for p in poses[8:11]] == ["gated"] * 3
    assert poses[11].status == "lost"
    assert poses[-1].status == "tracking" and poses[-1].place == pytest.approx(211, abs=1.0)


def test_inconsistent_estimates_do_not_start_a_track():
    tr = tracker(300)
    poses = feed(tr, [10, 150, 40, 270, 90, 5, 200, 120])
    assert all(p.status == "initialising" and p.reason == "collecting" for p in poses)


def test_low_quality_estimates_weigh_less():
    """Same innovation, smaller margin: a smaller step towards the measurement."""
    steps = {}
    for margin in (1.0, 0.1):
        tr = tracker(200)
        feed(tr, [10, 11, 12, 13, 14, 15], margin=1.0)
        before = float(tr.kf.x[0, 0]) + float(tr.kf.x[1, 0])  # predicted at the next bin
        p = feed(tr, [18], margin=margin, t0=6.0)[0]
        assert p.reason == "accepted"
        steps[margin] = p.s - before
    assert 0 < steps[0.1] < steps[1.0]


def test_positions_give_xy_heading_and_a_2x2_covariance():
    # an L-shaped route: east 10 places 2 m apart, then north
    pos = [(2.0 * i, 0.0) for i in range(10)] + [(18.0, 2.0 * j) for j in range(1, 11)]
    tr = tracker(positions=pos)
    assert tr.route.units == "m" and tr.route.length == pytest.approx(38.0)
    poses = feed(tr, list(range(0, 8)))
    p = poses[-1]
    assert p.status == "tracking" and p.units == "m"
    assert p.place == pytest.approx(7, abs=0.5) and p.s == pytest.approx(14.0, abs=1.0)
    assert p.xy[1] == pytest.approx(0.0) and p.heading == pytest.approx(0.0)
    assert p.v == pytest.approx(2.0, abs=0.2) and p.velocity_xy[0] == pytest.approx(p.v)
    c = np.array(p.cov_xy).reshape(2, 2)
    np.testing.assert_allclose(c, c.T)
    assert np.all(np.linalg.eigvalsh(c) > 0)
    assert c[0, 0] == pytest.approx(p.var_s)  # along the route = along x here
    poses = feed(tr, list(range(8, 16)), t0=8.0)
    p = poses[-1]
    assert p.xy[0] == pytest.approx(18.0, abs=0.5) and p.heading == pytest.approx(math.pi / 2, abs=0.01)
    c = np.array(p.cov_xy).reshape(2, 2)
    assert c[1, 1] == pytest.approx(p.var_s)  # now along y


def test_heading_variance_is_small_on_a_straight_and_large_at_a_corner():
    pos = [(2.0 * i, 0.0) for i in range(10)] + [(18.0, 2.0 * j) for j in range(1, 11)]
    tr = tracker(positions=pos)
    p = feed(tr, list(range(0, 5)))[-1]  # on the eastward straight, far from the corner
    assert p.status == "tracking" and p.heading_var is not None
    assert p.heading_var < 1e-6
    assert p.body()["heading_var"] == p.heading_var
    route = tr.route
    at_corner = route.heading_variance(18.0, 1.0)
    assert at_corner > 0.1  # a quarter turn within reach: (pi/2)^2 ~ 2.5 at most
    assert route.heading_variance(18.0, 25.0) > route.heading_variance(4.0, 25.0)


def test_a_loop_route_is_tracked_across_its_end():
    n = 60
    ang = 2 * math.pi * np.arange(n) / n
    pos = [(10 * math.cos(a), 10 * math.sin(a)) for a in ang]
    tr = tracker(positions=pos, loop=True)
    assert tr.route.loop and tr.route.length == pytest.approx(n * 2 * 10 * math.sin(math.pi / n))
    est = [(50 + i) % n for i in range(25)]  # 50 .. 59, 0 .. 14
    poses = feed(tr, est)
    assert all(p.status == "tracking" for p in poses[3:])
    assert all(p.reason in ("accepted", "initialised", "collecting") for p in poses)
    places = [p.place for p in poses[3:]]
    unwrapped = np.unwrap(np.array(places) * 2 * np.pi / n) * n / (2 * np.pi)
    assert np.all(np.diff(unwrapped) > 0.5)  # steadily forward through the join
    assert poses[-1].place == pytest.approx(14, abs=1.0)
    # the same estimates on an open route: the jump 59 -> 0 is an alias, gated
    open_tr = tracker(positions=pos, loop=False)
    assert any(p.reason == "gated" for p in feed(open_tr, est))


def test_route_from_map_places_and_the_loop_flag():
    r = track.Route.from_places([(0, 0), None, (2, 0)])
    assert r.units == "places"  # not every place has a position
    r = track.Route.from_places([(0, 0), (0, 0), (0, 0), (3, 4)])  # a stop while mapping
    assert r.s.tolist() == [0, 0, 0, 5] and r.place_at(0.0) == pytest.approx(1.0)
    assert r.local_spacing(1) > 0


def test_pose_body_passes_the_protocol_decoder():
    tr = tracker(positions=[(float(i), 0.0) for i in range(30)])
    for p in feed(tr, [3, 4, None, 5, 6, 7, 20, 8]):
        body = protocol.pose_body(**p.body(), map_id="abc", bin=1)
        msg = protocol.decode(protocol.encode(protocol.stamp(body, protocol.SCHEMA_POSE, "r1", 1)), protocol.SCHEMA_POSE)
        assert msg["status"] == p.status and msg["measurement"]["reason"] == p.reason
        if p.status == "tracking":
            assert len(msg["covariance"]) == 4 and len(msg["along_covariance"]) == 4 and msg["units"] == "m"
        else:
            assert msg["position"] is None and msg["place"] is None


class FakePublisher:
    def __init__(self, name):
        self.name, self.bodies = name, []

    def put(self, body):
        self.bodies.append(body)


class FakeBus:
    def __init__(self):
        self.pubs = {}

    def publisher(self, name, schema, **kw):
        self.pubs[name] = FakePublisher(name)
        return self.pubs[name]


def _loaded(map_id, positions):
    from types import SimpleNamespace

    places = [SimpleNamespace(position=p) for p in positions]
    return SimpleNamespace(map_id=map_id, map=SimpleNamespace(places=places, matching={}))


def _est(i, place):
    from lensd.daemon.localiser import Estimate

    ok = place is not None
    return Estimate(bin=i, bin_start_us=i * 10**6, bin_end_us=(i + 1) * 10**6, status="ok" if ok else "no_estimate",
                    place=place, name=None, position=None, score=1.0 if ok else None, margin=1.0 if ok else None,
                    top_k=((place, 1.0),) if ok else (), warmup=False, bins_seen=4, sequence_length=4, spikes=50,
                    map_id="m")


def test_pose_output_resets_on_a_map_swap_and_takes_new_noise_settings():
    from lensd.daemon.pose import PoseOutput

    cfg = Config(track=TrackConfig(enabled=True))
    out = PoseOutput(cfg)
    bus = FakeBus()
    out.on_bus(bus)
    a = _loaded("A", [(float(i), 0.0) for i in range(50)])
    out.on_map(a)
    for i in range(6):
        out.on_estimate(_est(i, 10 + i), a)
    pub = bus.pubs[protocol.KEY_POSE]
    assert pub.bodies[-1]["status"] == "tracking" and pub.bodies[-1]["map_id"] == "A"
    out.on_estimate(_est(0, 3), a)  # the device was reopened: its clock starts again
    assert pub.bodies[-1]["status"] == "initialising"
    b = _loaded("B", [None] * 40)
    out.on_map(b)
    out.on_estimate(_est(6, 3), b)
    assert pub.bodies[-1]["status"] == "initialising" and pub.bodies[-1]["map_id"] == "B"
    assert pub.bodies[-1]["units"] == "places"
    assert out.status()["status"] == "initialising" and out.status()["reason"] is None
    out.on_config(Config(track=TrackConfig(enabled=True, process_noise=0.7, gate_sigma=5.0)))
    assert out.tracker.settings.process_noise == 0.7 and out.tracker.settings.gate_sigma == 5.0
    assert out.status()["process_noise"] == 0.7


def test_without_filterpy_the_pose_is_off_and_status_says_why():
    from lensd.daemon.pose import PoseOutput
    from lensd.daemon.service import Daemon

    def absent():
        raise missing_package("the pose track", "filterpy", "track")

    cfg = Config(track=TrackConfig(enabled=True))
    out = PoseOutput(cfg, load_filter=absent)
    bus = FakeBus()
    out.on_bus(bus)
    out.on_map(_loaded("A", [None] * 20))
    out.on_estimate(_est(0, 3), None)
    assert bus.pubs == {}  # nothing declared, nothing sent
    d = Daemon(cfg, outputs=[out])
    st = d.status_body()
    protocol.validate(protocol.stamp(st, protocol.SCHEMA_STATUS, "r1", 0))
    assert st["track"]["enabled"] is True and "pip install 'lensd[track]'" in st["track"]["reason"]
    from lensd.cli.watch import render_status

    assert any(line.startswith("pose track pose off:") and "lensd[track]" in line for line in render_status(st))


def test_daemon_adds_the_pose_output_only_with_the_track_on():
    from lensd.daemon.service import Daemon

    assert not any(o.name == "track" for o in Daemon(Config()).outputs)
    assert [o.name for o in Daemon(Config(track=TrackConfig(enabled=True))).outputs] == ["track"]


def test_watch_shows_the_pose_and_its_state():
    from lensd.cli.watch import pose_text

    tr = tracker(positions=[(float(i), 0.0) for i in range(30)])
    p = feed(tr, [3, 4, 5, 6])[-1]
    body = protocol.pose_body(**p.body(), map_id="abc")
    text = pose_text(body)
    assert text.startswith(f"{p.xy[0]:.1f},0.0 ±") and float(text.split("±")[1]) == pytest.approx(math.sqrt(p.var_s), abs=0.06)
    places = protocol.pose_body(status="tracking", place=42.26, along_covariance=[4.0, 0, 0, 1], units="places")
    assert pose_text(places) == "p42.3 ±2.0"
    assert pose_text(protocol.pose_body(status="initialising")) == "init"
    assert pose_text(protocol.pose_body(status="lost", since_fix_s=12.2)) == "lost 12s"


def test_the_documented_pose_example_is_what_the_decoder_accepts():
    import json
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    section = doc[doc.index("## lensd.pose/1"):doc.index("## lensd.power/1")]
    example = json.loads(re.search(r"Example:\s*```\s*(\{.*?\})\s*```", section, re.S).group(1))
    assert protocol.decode(protocol.encode(example), protocol.SCHEMA_POSE)["status"] == "tracking"
    documented = set(re.findall(r"^\| `(\w+)` \|", section, re.M))
    tr = tracker(positions=[(float(i), 0.0) for i in range(30)])
    sent = set(protocol.pose_body(**feed(tr, [3, 4, 5, 6])[-1].body(), map_id="m", bin=3))
    assert sent == documented == set(example) - {"schema", "robot_id", "seq", "stamp", "mono"}


def test_every_measurement_reaches_filterpy_as_a_column_beside_a_column_state():
    """The shape filterpy 2.0.0 needs when H is explicit (it no longer reshapes z then)."""
    from filterpy.kalman import KalmanFilter

    seen = []

    class Recording(KalmanFilter):
        def update(self, z, R=None, H=None):
            seen.append((np.shape(z), np.shape(self.x), None if H is None else np.shape(H)))
            super().update(z, R=R, H=H)
            assert np.shape(self.x) == (2, 1)

    route = track.Route.from_places([None] * 100)
    tr = track.Tracker(route, kalman_factory=lambda dx, dz: Recording(dim_x=dx, dim_z=dz))
    feed(tr, [5, 6, 7, 8, 9, 40, 11, 12])
    assert len(seen) >= 4 and all(s == ((1, 1), (2, 1), (1, 2)) for s in seen)


def test_eval_figures_agree_with_the_matcher_metrics_and_give_metres_with_positions():
    from types import SimpleNamespace

    from lensd.core import metrics
    from lensd.maps import pipeline

    rng = np.random.default_rng(1)
    R, Q, L = 60, 80, 4
    truth_place = (np.arange(Q) * 0.75).astype(int)  # the query drives slower than the map
    single = rng.normal(0, 1, (Q, R))
    single[np.arange(Q), truth_place] += 2.5
    gt = np.zeros((Q, R))
    gt[np.arange(Q), truth_place] = 1
    spacing = 3.0
    m = SimpleNamespace(places=[SimpleNamespace(position=(spacing * i, 0.0)) for i in range(R)], matching={})
    r = pipeline.evaluate_track(m, single, np.full(Q, 50.0), gt, L, tolerance=2)
    ev, _, _ = pipeline.evaluate_sequence(single, metrics.tolerance_truth(gt, 2), L)
    assert r["raw"]["recall_at_1"] == pytest.approx(ev.recall[1], abs=1e-4)  # two implementations, one answer
    # a straight route with even spacing: metres are places x spacing
    assert r["raw"]["error_m"]["mean"] == pytest.approx(r["raw"]["error_places"]["mean"] * spacing, rel=1e-3)
    assert r["track"]["units"] == "m" and "error_m" in r["track"]
    assert r["track"]["recall_at_1"] >= r["raw"]["recall_at_1"]


# --- re-seeding from an outside pose (/initialpose) -----------------------------------------


def l_route():
    """Places every 2 m east along y = 0 for 20 m, then north along x = 20 for 20 m."""
    pos = [(x, 0.0) for x in range(0, 21, 2)] + [(20.0, y) for y in range(2, 21, 2)]
    return track.Route.from_places(pos)


def test_nearest_point_of_the_route_and_its_heading():
    r = l_route()
    s, d, h = r.nearest(7.0, 1.5)
    assert (s, d, h) == pytest.approx((7.0, 1.5, 0.0))
    s, d, h = r.nearest(21.0, 10.0)  # beside the northward leg
    assert (s, d, h) == pytest.approx((30.0, 1.0, math.pi / 2))
    s, d, _ = r.nearest(-3.0, -4.0)  # before the start: the start, 5 m away
    assert (s, d) == pytest.approx((0.0, 5.0))
    with pytest.raises(ValueError):
        track.Route.from_places([None] * 5).nearest(0, 0)


def test_seed_projects_the_covariance_on_the_route_and_refuses_far_poses():
    r = l_route()
    seed = track.seed_from_pose(r, 21.0, 10.0, (0.1, 0.0, 0.0, 0.9), max_distance_m=3.0)
    assert seed.s == pytest.approx(30.0) and seed.var_s == pytest.approx(0.9)  # along the leg: y's variance
    assert seed.place == pytest.approx(15.0) and seed.distance_m == pytest.approx(1.0)
    east = track.seed_from_pose(r, 7.0, 0.0, (0.1, 0.0, 0.0, 0.9), max_distance_m=3.0)
    assert east.var_s == pytest.approx(0.1)
    zero = track.seed_from_pose(r, 7.0, 0.0, (0.0, 0.0, 0.0, 0.0), max_distance_m=3.0)
    assert zero.var_s > 0
    with pytest.raises(track.SeedRefused, match="from the route"):
        track.seed_from_pose(r, 10.0, 8.0, (0.1, 0, 0, 0.1), max_distance_m=3.0)
    with pytest.raises(track.SeedRefused, match="no positions"):
        track.seed_from_pose(track.Route.from_places([None] * 5), 0.0, 0.0, (0.1, 0, 0, 0.1), 3.0)


def test_a_requested_seed_starts_the_track_there_on_the_next_bin():
    r = l_route()
    tr = track.Tracker(r)
    feed(tr, [2, 3, 4])  # tracking near place 3 (6 m)
    assert tr.status == "tracking"
    tr.request_seed(track.seed_from_pose(r, 20.5, 14.0, (0.04, 0, 0, 0.04), 3.0))
    assert tr.status == "tracking" and abs(tr.kf.x[0, 0] - 34.0) > 10  # not yet applied
    pose = tr.update(5.0, None)
    assert pose.reason == "seeded" and pose.status == "tracking" and tr.seeds == 1
    assert pose.s == pytest.approx(34.0) and pose.cov_sv[0] == pytest.approx(0.04)
    assert pose.xy == pytest.approx((20.0, 14.0)) and pose.v == 0.0
    # the old estimates near place 4 are now gated against the seed; estimates near it are used
    assert tr.update(6.0, 4, score=1.0, margin=1.0, spikes=100, bins=4).reason == "gated"
    assert tr.update(7.0, 17, score=1.0, margin=1.0, spikes=100, bins=4).reason == "accepted"
    # from lost or initialising too
    tr2 = track.Tracker(r)
    tr2.request_seed(track.seed_from_pose(r, 7.0, 0.0, (0.04, 0, 0, 0.04), 3.0))
    pose = tr2.update(1.0, 3, score=1.0, margin=1.0, spikes=100, bins=4)
    assert pose.status == "tracking" and pose.reason == "accepted"
    # a reset (map swap) drops a seed not yet applied
    tr3 = track.Tracker(r)
    tr3.request_seed(track.seed_from_pose(r, 7.0, 0.0, (0.04, 0, 0, 0.04), 3.0))
    tr3.reset()
    assert tr3.update(1.0, None).status == "initialising"
