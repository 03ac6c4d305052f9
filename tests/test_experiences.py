"""Maps that learn from every repeat: a repeat over the mapped route adds experiences of
existing places (ids unchanged, the host merges by place), bins beyond it new places, and
a drive that only duplicates is never silently doubled (lensd/core/experiences.py,
lensd/teach/build.extend)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lensd.cli import main as cli
from lensd.core import experiences, matching
from lensd.core.events import slice_time
from lensd.io import mapfile, synth
from lensd.io.mapfile import MapError, Place
from lensd.io.recording import EventRecorder
from lensd.maps import pipeline
from lensd.teach import build as teach
from lensd.teach import route


def fake(of, n=None):
    n = len(of) if of is not None else n
    return SimpleNamespace(places=[Place(i) for i in range(n)], matching={} if of is None else {"experiences": of})


def test_the_rules_of_experience_lists():
    assert experiences.experience_of(fake(None, 3)) is None and experiences.n_places(fake(None, 3)) == 3
    m = fake([0, 1, 2, 0, 2, 3, 1])
    assert list(experiences.experience_of(m)) == [0, 1, 2, 0, 2, 3, 1]
    assert experiences.n_places(m) == 4 and list(experiences.roots(m)) == [0, 1, 2, 5]
    assert list(experiences.counts(m)) == [2, 2, 2, 1]
    merged = experiences.merge(m, np.array([[1.0, 2.0, 3.0, 5.0, 0.0, 7.0, -1.0]]))
    assert merged.tolist() == [[5.0, 2.0, 3.0, 7.0]]
    for bad in ([1, 0], [0, 2], [0, 0, 3], [0, True], [0, 1.5]):
        with pytest.raises(experiences.ExperienceError):
            experiences.experience_of(fake(bad))
    with pytest.raises(experiences.ExperienceError):
        experiences.experience_of(SimpleNamespace(places=[Place(0), Place(1)], matching={"experiences": [0]}))


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    """A 16 s street: its reference drive (the teach) and its query (a repeat of the same
    route), as recordings with positions; and the reference's second half alone."""
    d = tmp_path_factory.mktemp("exp")
    pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=16.0))
    out = {}
    for name, trav in (("ref", pair.reference), ("qry", pair.query)):
        with EventRecorder(d / f"{name}.npy") as r:
            r.append(trav.events)
        (d / f"{name}.csv").write_text(synth.positions_csv(trav))
        out[name] = (d / f"{name}.npy", route.parse_positions(synth.positions_csv(trav)))
    head = d / "head.npy"
    with EventRecorder(head) as r:
        r.append(np.array(slice_time(pair.reference.events, 0, 8_000_000)))
    out["head"] = (head, out["ref"][1])
    out["dir"] = d
    return out


@pytest.fixture(scope="module")
def base(drives):
    rec, track = drives["head"]
    m, _ = teach.build_map(rec, track=track, every_s=1.0, sequence_length=3, model="template")
    return m


def test_a_repeat_adds_experiences_not_places(drives, base, tmp_path):
    rec, track = drives["ref"]  # the teach drive again, its first half already mapped
    out, rep = teach.extend(base, rec, track=track, every_s=1.0, earlier=None)
    n_old = experiences.n_places(base)
    assert n_old == 8 and rep["places"] == 16
    # the first half revisits the mapped places, the second half lies beyond them
    # (a stop of the teach drive just past the cut puts a few more bins on the last mapped place)
    assert 8 <= rep["experiences"] <= 13 and rep["new_places"] == 16 - rep["experiences"]
    assert experiences.n_places(out) == n_old + rep["new_places"] and out.shape[2] == base.shape[2] + 16
    assert "positions" in rep["experiences_by"]
    # ids unchanged: the old places are the old neurons, named and placed as before
    assert experiences.place_list(out)[:n_old] == base.places
    of = experiences.experience_of(out)
    assert list(of[:n_old]) == list(range(n_old)) and of[n_old:n_old + rep["experiences"]].max() < n_old
    assert pipeline.old_rows_unchanged(base, out) and pipeline.place_fit(out, out.shape[2]).fits
    # a file round trip keeps it, and the daemon's loader takes it
    from lensd.config import MatcherConfig
    from lensd.daemon.localiser import prepare_map

    path = tmp_path / "ext.lensmap"
    mapfile.save(out, path)
    back = mapfile.load(path)
    assert list(experiences.experience_of(back)) == list(of) and back.map_id == out.map_id
    lm = prepare_map(path.read_bytes(), str(path), MatcherConfig())
    assert lm.places == experiences.n_places(out) and lm.neurons == out.shape[2]
    assert lm.summary["places"] == experiences.n_places(out)
    # scores are per place, the matcher runs over places
    scores = pipeline.scores(out, np.ones((2, out.shape[2])))
    assert scores.shape == (2, experiences.n_places(out))
    assert matching.matcher_for_map(out).n_places == experiences.n_places(out) if hasattr(
        matching.matcher_for_map(out), "n_places") else True
    # extending again: the experienced map keeps its ids, a further repeat adds to them
    again, rep2 = teach.extend(out, drives["qry"][0], track=drives["qry"][1], every_s=1.0, earlier=None)
    assert experiences.place_list(again)[: experiences.n_places(out)] == experiences.place_list(out)
    assert rep2["experiences"] >= 10 and experiences.counts(again).max() >= 3


def test_off_doubles_and_without_positions_or_drives_it_says_so(drives, base):
    rec, track = drives["head"]
    off, rep = teach.extend(base, rec, track=track, every_s=1.0, earlier=None, experiences="off")
    assert rep["experiences"] == 0 and experiences.n_places(off) == 16 and experiences.experience_of(off) is None
    blind, rep = teach.extend(base, rec, every_s=1.0, earlier=None)
    assert rep["experiences"] == 0 and rep["experiences_by"] == "none" and "doubling" in rep["experiences_note"]
    # with the map's own drive at hand, localisation finds the repeat
    found, rep = teach.extend(base, rec, every_s=1.0, earlier=[rec])
    assert rep["experiences"] >= 5 and "localisation" in rep["experiences_by"]
    assert experiences.n_places(found) == 8 + rep["new_places"]
    with pytest.raises(teach.TeachError):
        teach.extend(base, rec, every_s=1.0, experiences="maybe")


def test_a_map_with_a_bad_experience_list_is_refused(base, tmp_path):
    from lensd.config import MatcherConfig
    from lensd.daemon.localiser import prepare_map

    bad = mapfile.loads(mapfile.dumps(base))
    bad.matching["experiences"] = [1] + list(range(1, len(bad.places)))
    with pytest.raises(MapError, match="experiences"):
        prepare_map(mapfile.dumps(bad), "bad", MatcherConfig())


def test_lensd_map_extend_and_eval_with_experiences(drives, base, tmp_path, capsys):
    import json

    d = drives["dir"]
    path = tmp_path / "base.lensmap"
    mapfile.save(base, path)
    assert cli.main(["map", "extend", str(path), "--events", str(d / "ref.npy"), "--positions", str(d / "ref.csv"),
                     "--place-every", "1", "--no-earlier", "--quiet", "--out", str(tmp_path / "ext.lensmap")]) == 0
    said = capsys.readouterr().out
    assert "experiences of mapped places (by positions" in said and "(8 places, 8 neurons)" in said
    assert cli.main(["eval", "--map", str(tmp_path / "ext.lensmap"), "--events", str(d / "qry.npy"), "--positions",
                     str(d / "qry.csv"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["references"] == experiences.n_places(mapfile.load(tmp_path / "ext.lensmap"))
