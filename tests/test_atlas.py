"""Atlases: segment planning, the file (round trip; refusals name the segment and why),
the seam pilot (forward, a robot turning back across a seam)."""
import numpy as np
import pytest

from lensd.core.network import TrainConfig
from lensd.io import atlas as atlasfile
from lensd.maps import atlas as core_atlas
from lensd.maps import pipeline


def counts(n=60, inputs=49, seed=0):
    rng = np.random.default_rng(seed)
    return rng.poisson(rng.gamma(2.0, 3.0, (n, inputs))).astype(np.float64)


def make(c, places):
    return pipeline.make_map(c, TrainConfig(seed=0), places=places, sequence_length=4, model="template")


@pytest.fixture(scope="module")
def small_atlas():
    return core_atlas.build_atlas(counts(), make, segment_places=24, overlap=10)


def test_plan_covers_the_route_with_overlaps():
    plan = core_atlas.plan_segments(100, 30, 10)
    assert plan[0][0] == 0 and plan[-1][1] == 100
    assert all(b - a <= 30 for a, b in plan)
    assert all(p[1] - q[0] >= 10 for p, q in zip(plan, plan[1:]))
    assert core_atlas.plan_segments(20, 30, 10) == [(0, 20)]


def test_atlas_round_trip(small_atlas, tmp_path):
    path = tmp_path / "route.lensatlas"
    atlasfile.save(small_atlas, path)
    back = atlasfile.load(path)
    assert back.atlas_id == small_atlas.atlas_id and back.places == 60
    assert [s.first for s in back.segments] == [s.first for s in small_atlas.segments]
    assert back.segments[1].map.places[0].name == f"place {back.segments[1].first}"


def _rebuild(a, **kw):
    return atlasfile.Atlas([atlasfile.Segment(s.first, s.map, s.data, s.map_id) for s in a.segments],
                           kw.get("overlap", a.overlap))


def test_refusals_name_the_segment_and_why(small_atlas):
    data = bytearray(atlasfile.dumps(small_atlas))
    with pytest.raises(atlasfile.AtlasError, match="hash mismatch"):
        atlasfile.loads(bytes(data[:-1]) + bytes([data[-1] ^ 1]))
    bad = _rebuild(small_atlas)
    bad.segments[2].first += 6  # now overlaps segment 1 by fewer places than the atlas needs
    with pytest.raises(atlasfile.AtlasError, match=r"segment 2 .*overlaps segment 1 by 4 places, the atlas needs 10"):
        atlasfile.dumps(bad)
    with pytest.raises(atlasfile.AtlasError, match=r"segment 0 .*less than two of its sequence windows"):
        atlasfile.dumps(_rebuild(small_atlas, overlap=6))
    # a corrupted segment inside a well-formed container: named, with the map's own reason
    good = atlasfile.dumps(small_atlas)
    hlen = atlasfile._PREAMBLE.unpack_from(good)[3]
    off = atlasfile._PREAMBLE.size + hlen + small_atlas.segments[0].data.__len__() + 40
    body = bytearray(good[:-32])
    body[off] ^= 0xFF
    import hashlib
    with pytest.raises(atlasfile.AtlasError, match=r"segment 1 \(atlas places 14\.\.37\): "):
        atlasfile.loads(bytes(body) + hashlib.sha256(bytes(body)).digest())


def test_seam_pilot_forward_and_turning_back(small_atlas):
    pilot = core_atlas.SeamPilot(small_atlas, hysteresis=1.0)
    s0 = pilot.seams[0]
    seg0, seg1 = small_atlas.segments[:2]
    assert seg1.first < s0 < seg0.stop  # the seam lies inside the overlap
    assert s0 - seg1.first >= 4 and seg0.stop - s0 >= 4  # a full window (L = 4) each side
    k, seen = 0, []
    for p in list(np.arange(0, s0 + 3, 0.5)) + list(np.arange(s0 + 3, s0 - 4, -0.5)):
        k = pilot.target(k, p)
        seen.append(k)
    assert seen[-1] == 0 and 1 in seen
    flips = sum(a != b for a, b in zip(seen, seen[1:]))
    assert flips == 2  # over once, back once: no chatter on the seam
    assert pilot.ahead(0, s0 - 2) == 1 and pilot.ahead(1, s0 + 2) == 0


def _frames(root, n=70, side=7, seed=1):
    from lensd.io.frames import write_png_gray

    rng = np.random.default_rng(seed)
    (root / "ref").mkdir()
    base = rng.gamma(2.0, 20.0, (n, side, side))
    for i in range(n):
        write_png_gray(root / "ref" / f"images_{i:05d}.png", np.clip(base[i], 0, 255).astype(np.uint8))
    return root / "ref"


def test_cli_train_segment_places_writes_an_atlas_check_and_info_show_it(tmp_path, capsys):
    from lensd.cli.main import main

    ref = _frames(tmp_path)
    out = tmp_path / "route.lensmap"
    assert main(["train", "--reference", str(ref), "--input-size", "7", "--sequence-length", "4",
                 "--segment-places", "30", "--out", str(out), "--quiet"]) == 0
    at = atlasfile.load(tmp_path / "route.lensatlas")
    assert at.places == 70 and len(at.segments) >= 3 and at.overlap == 10
    capsys.readouterr()
    assert main(["map", "check", str(tmp_path / "route.lensatlas")]) == 0
    text = capsys.readouterr().out
    assert "segment 2" in text and "fits" in text
    assert main(["map", "info", str(tmp_path / "route.lensatlas")]) == 0
    import json
    info = json.loads(capsys.readouterr().out)
    assert info["atlas_id"] == at.atlas_id and info["segments"][1]["first"] == at.segments[1].first
    assert main(["map", "check", "--inputs", "49"]) == 0
    text = capsys.readouterr().out
    import re
    most = [int(re.search(r"(\d+) places", line).group(1)) for line in text.splitlines()[1:]]
    assert len(most) == 2 and min(most) >= 2048  # template and stdp, 49 inputs


def test_watch_and_status_show_the_segment():
    from lensd.cli.watch import place_text, render_status

    assert place_text({"status": "ok", "place": 5, "name": "n", "segment": 1, "atlas_place": 21}) == "21 s1 n"
    assert place_text({"status": "ok", "place": 5, "name": None}) == "5"
    st = {"state": "running", "device": {}, "map": {"map_id": "m", "places": 16, "shape": [100, 100, 16], "source": "x",
                                                    "atlas_id": "a1", "segment": 1, "segments": 3, "segment_first": 8,
                                                    "atlas_places": 30}}
    assert any(line.startswith("atlas      a1: segment 1 of 3") for line in render_status(st))


def test_relocalisation_finds_the_right_segment_and_stops_when_its_budget_is_spent(small_atlas):
    rng = np.random.default_rng(5)
    c = counts()  # the traverse the atlas was made from
    seg = small_atlas.segments[2]
    lo = max(small_atlas.segments[1].stop, seg.first)  # places only segment 2 has
    query = c[lo:lo + 6] + rng.poisson(1.0, (6, c.shape[1]))
    singles, acts = [], []
    for s in small_atlas.segments:
        resp = pipeline.responses(s.map, query, "chip")
        singles.append(pipeline.scores(s.map, resp, "chip"))
        acts.append(resp.sum(axis=1))
    maps = [s.map for s in small_atlas.segments]
    got = core_atlas.relocalise(singles, acts, maps, 4)
    assert got.done and got.segment == 2 and abs(seg.first + got.place - (lo + 5)) <= 2
    # every segment's score is kept (the daemon's checks weigh the winner against the segment in use)
    assert sorted(got.scores) == list(range(len(maps))) and got.scores[2] == got.score == max(got.scores.values())
    ticks = iter(range(100))
    cut = core_atlas.relocalise(singles, acts, maps, 4, budget_s=2.5, clock=lambda: float(next(ticks)))
    assert not cut.done and cut.tried == 2 and cut.of == len(maps)
    # a stopping daemon ends the search between two segments (its thread is joined at close)
    calls = iter([False, True])
    halt = core_atlas.relocalise(singles, acts, maps, 4, stop=lambda: next(calls, True))
    assert not halt.done and halt.tried == 1
