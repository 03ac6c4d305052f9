"""``lensd map choose``: every map x online matcher on one labelled repeat, the best written
out — frames with a ground truth and event recordings with positions."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from helpers import write_frame_pair

from lensd.cli.main import main
from lensd.io import mapfile, synth
from lensd.io.frames import write_png_gray
from lensd.io.recording import EventRecorder
from lensd.maps.evaluate import ONLINE_MATCHERS, beats, best_pipeline, fewest_blocks, sign_test

R, Q = 20, 24  # query q was taken at place q % 20
FAST_STDP = ["--model", "stdp", "--features", "16", "--epochs-feat", "8", "--epochs-out", "16", "--quiet"]


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    """A tiny traverse pair of 7x7 frames with ground truth, and a template and an STDP map of it."""
    root = tmp_path_factory.mktemp("choose")
    write_frame_pair(root, R, Q, noise=60, seed=3)
    base = ["train", "--reference", str(root / "ref"), "--sequence-length", "3"]
    assert main([*base, "--out", str(root / "t.lensmap"), "--quiet"]) == 0
    assert main([*base, "--out", str(root / "s.lensmap"), *FAST_STDP]) == 0
    return root


def _choose(route, *args, capsys, said: list | None = None) -> dict:
    capsys.readouterr()
    assert main(["map", "choose", *args, "--query", str(route / "qry"), "--ground-truth", str(route / "gt.npy"),
                 "--tolerance", "1", "--json"]) == 0
    out = capsys.readouterr()
    if said is not None:
        said.append(out.err)
    return json.loads(out.out.strip().splitlines()[-1])


def _eval_r1(path, route, capsys, L=3) -> float:
    capsys.readouterr()
    assert main(["eval", "--map", str(path), "--query", str(route / "qry"), "--ground-truth", str(route / "gt.npy"),
                 "--tolerance", "1", "--sequence-length", str(L), "--json"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])["lens"]["recall"]["1"]


def test_choose_writes_the_best_pipeline_and_eval_agrees(route, tmp_path, capsys):
    out = tmp_path / "chosen.lensmap"
    res = _choose(route, "--map", str(route / "t.lensmap"), "--map", str(route / "s.lensmap"), "--out", str(out),
                  capsys=capsys)
    rows = res["pipelines"]
    # every map with every online matcher, each map's own first (template: paced, stdp: diagonal)
    assert [(r["map"], r["matcher"]) for r in rows] == [
        ("t.lensmap", "paced"), ("t.lensmap", "flexible"), ("t.lensmap", "diagonal"),
        ("s.lensmap", "diagonal"), ("s.lensmap", "paced"), ("s.lensmap", "flexible")]
    chosen = next(r for r in rows if (r["map"], r["matcher"]) == (res["chosen"]["map"], res["chosen"]["matcher"]))
    # the default (the first map's own matcher) unless something did better
    assert chosen is rows[0] or chosen["recall_at_1"] > rows[0]["recall_at_1"]
    best = chosen["recall_at_1"]
    m = mapfile.load(out)
    src = mapfile.load(route / res["chosen"]["map"])
    assert m.kind == res["chosen"]["kind"] and m.matching["kind"] == res["chosen"]["matcher"]
    assert m.sequence_length == 3 and res["map_id"] == m.map_id
    assert m.training["chosen"]["pipelines"] == rows
    # everything but the matcher, the length and the table is the chosen map's, byte for byte
    assert mapfile.dumps(replace(m, matching=src.matching, training=src.training)) == mapfile.dumps(src)
    # each row is what lensd eval gives for that map and matcher; the written map evaluates as its row
    for name, matcher in (("t.lensmap", "flexible"), ("s.lensmap", "paced")):
        capsys.readouterr()
        assert main(["eval", "--map", str(route / name), "--query", str(route / "qry"), "--ground-truth",
                     str(route / "gt.npy"), "--tolerance", "1", "--sequence-length", "3", "--matcher", matcher,
                     "--json"]) == 0
        r1 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["lens"]["recall"]["1"]
        assert r1 == pytest.approx(next(r["recall_at_1"] for r in rows if (r["map"], r["matcher"]) == (name, matcher)),
                                   abs=1e-4)
    assert _eval_r1(out, route, capsys) == pytest.approx(best, abs=1e-4)


def test_one_map_chooses_its_matcher_and_a_tie_goes_to_the_first(route, tmp_path, capsys):
    out = tmp_path / "s.lensmap"
    res = _choose(route, "--map", str(route / "s.lensmap"), "--out", str(out), capsys=capsys)
    rows = res["pipelines"]
    assert [r["matcher"] for r in rows] == ["diagonal", "paced", "flexible"]
    m = mapfile.load(out)
    assert m.kind == "stdp" and m.matching["kind"] == res["chosen"]["matcher"]
    # the same map twice: its copy never beats it
    res = _choose(route, "--map", str(route / "t.lensmap"), "--map", str(route / "t.lensmap"), "--out",
                  str(tmp_path / "t2.lensmap"), capsys=capsys)
    rows = res["pipelines"]
    assert [r["recall_at_1"] for r in rows[:3]] == [r["recall_at_1"] for r in rows[3:]]
    assert res["chosen"]["map"] == "t.lensmap" and "sign test" in res["rule"]
    assert res["blocks"] == (Q - 2) // 3  # 22 scored queries (the first L - 1 are warm-up), blocks of L = 3
    # too few blocks of L for the test ever to leave the default: it says so
    said: list = []
    res = _choose(route, "--map", str(route / "t.lensmap"), "--map", str(route / "s.lensmap"), "--sequence-length",
                  "6", "--out", str(tmp_path / "t6.lensmap"), capsys=capsys, said=said)
    assert res["blocks"] == (Q - 5) // 6 == 3 and res["chosen"] == {"map": "t.lensmap", "kind": "template",
                                                                     "matcher": "paced"}
    assert "cannot choose anything else" in said[0]
    assert "cannot choose" not in _choose_err(route, tmp_path, capsys)
    assert mapfile.load(tmp_path / "t2.lensmap").training["chosen"]["pipelines"] == rows


def _choose_err(route, tmp_path, capsys) -> str:
    said: list = []
    _choose(route, "--map", str(route / "t.lensmap"), "--out", str(tmp_path / "e.lensmap"), capsys=capsys, said=said)
    return said[0]


def _row(correct):
    c = [bool(x) for x in correct]
    return {"recall_at_1": sum(c) / len(c), "correct": c}


def test_the_default_stays_unless_beaten_beyond_chance():
    L = 4
    base = _row([1, 0, 0, 0] * 10)  # 10 blocks of 4 queries, one right in each
    better = _row([1, 1, 0, 0] * 10)  # better in all 10 blocks: p = 2**-10
    best = _row([1, 1, 1, 0] * 10)
    lucky = _row([1, 1, 0, 0] * 3 + [1, 0, 0, 0] * 7)  # better in 3 blocks, worse in none: p = 1/8
    worse = _row([0, 0, 0, 0] * 10)
    assert sign_test(10, 0) == pytest.approx(2.0 ** -10) and sign_test(0, 0) == 1.0
    assert sign_test(3, 0) == pytest.approx(0.125) and sign_test(8, 2) == pytest.approx(56 / 1024)
    assert beats(better, base, L) and not beats(lucky, base, L) and not beats(worse, base, L)
    assert best_pipeline([base, lucky, worse], L) == 0  # higher Recall@1, but within chance
    assert best_pipeline([base, better, best, lucky], L) == 2  # the best of those that beat it
    assert best_pipeline([base, best, _row(best["correct"])], L) == 1  # the earlier of equals
    # blocks of the sequence length: one block of 40 is a single trial, never enough
    assert not beats(best, base, 40) and best_pipeline([base, best], 40) == 0
    assert best_pipeline([base]) == 0
    assert fewest_blocks() == 5 and fewest_blocks(0.01) == 7
    # ahead in all of five blocks passes (p = 1/32), in all of four does not (1/16)
    assert beats(_row([1, 1, 0, 0] * 5), _row([1, 0, 0, 0] * 5), L)
    assert not beats(_row([1, 1, 0, 0] * 4), _row([1, 0, 0, 0] * 4), L)
    with pytest.raises(ValueError):
        best_pipeline([])
    assert ONLINE_MATCHERS == ("paced", "flexible", "diagonal")


def test_choose_refuses_what_it_cannot_compare(route, tmp_path, capsys):
    out = tmp_path / "x.lensmap"
    t = str(route / "t.lensmap")
    assert main(["train", "--reference", str(route / "ref"), "--sequence-length", "3", "--segment-places", "12",
                 "--overlap", "6", "--out", str(tmp_path / "a.lensmap"), "--quiet"]) == 0
    cases = {
        "no repeat": (["--map", t, "--out", str(out)], "one repeat"),
        "frames without truth": (["--map", t, "--out", str(out), "--query", str(route / "qry")], "--ground-truth"),
        "an atlas": (["--map", str(tmp_path / "a.lensatlas"), "--out", str(out), "--query", str(route / "qry"),
                      "--ground-truth", str(route / "gt.npy")], "single maps"),
        "too long": (["--map", t, "--out", str(out), "--query", str(route / "qry"), "--ground-truth",
                      str(route / "gt.npy"), "--sequence-length", "30"], "longer than the repeat"),
    }
    for name, (args, said) in cases.items():
        capsys.readouterr()
        assert main(["map", "choose", *args]) == 2, name
        assert said in capsys.readouterr().err, name
    # maps of different drives (another number of places)
    (tmp_path / "ref12").mkdir()
    for i in range(12):
        write_png_gray(tmp_path / "ref12" / f"images_{i:05d}.png", np.full((7, 7), 10 * i, np.uint8))
    other = tmp_path / "o.lensmap"
    assert main(["train", "--reference", str(tmp_path / "ref12"), "--out", str(other), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["map", "choose", "--map", t, "--map", str(other), "--out", str(out), "--query", str(route / "qry"),
                 "--ground-truth", str(route / "gt.npy")]) == 2
    assert "different numbers of places" in capsys.readouterr().err and not out.exists()


def _record(path, events):
    with EventRecorder(path) as rec:
        for i in range(0, len(events), 200_000):
            rec.append(events[i : i + 200_000])


def test_choose_on_a_recorded_repeat_with_positions(tmp_path, capsys):
    pair = synth.generate_route(synth.RouteConfig(seed=5, duration_s=20.0))
    for name, drive in (("ref", pair.reference), ("qry", pair.query)):
        _record(tmp_path / f"{name}.npy", drive.events)
        (tmp_path / f"{name}.csv").write_text(synth.positions_csv(drive))
    base = ["train", "--events", str(tmp_path / "ref.npy"), "--positions", str(tmp_path / "ref.csv"),
            "--sequence-length", "3"]
    assert main([*base, "--out", str(tmp_path / "t.lensmap"), "--quiet"]) == 0
    assert main([*base, "--out", str(tmp_path / "s.lensmap"), *FAST_STDP]) == 0
    out = tmp_path / "c.lensmap"
    capsys.readouterr()
    assert main(["map", "choose", "--map", str(tmp_path / "t.lensmap"), "--map", str(tmp_path / "s.lensmap"),
                 "--events", str(tmp_path / "qry.npy"), "--positions", str(tmp_path / "qry.csv"), "--out", str(out),
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["ground_truth"] == "positions" and res["tolerance_m"] > 0 and len(res["pipelines"]) == 6
    rows = res["pipelines"]
    chosen = next(r for r in rows if (r["map"], r["matcher"]) == (res["chosen"]["map"], res["chosen"]["matcher"]))
    assert chosen is rows[0] or chosen["recall_at_1"] > rows[0]["recall_at_1"]
    best = chosen["recall_at_1"]
    m = mapfile.load(out)
    assert m.matching["kind"] == res["chosen"]["matcher"] and m.kind == res["chosen"]["kind"]
    capsys.readouterr()
    assert main(["eval", "--map", str(out), "--events", str(tmp_path / "qry.npy"), "--positions",
                 str(tmp_path / "qry.csv"), "--json"]) == 0
    r1 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["lens"]["recall"]["1"]
    assert r1 == pytest.approx(best, abs=1e-4)
