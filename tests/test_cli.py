"""The ``lensd`` command line end to end: train, map info / check, eval."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import write_frame_pair

from lensd.cli.main import main
from lensd.errors import EX_DATAERR
from lensd.io import mapfile

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
BRISBANE = DATA / "brisbane-event-vpr"

R, Q = 20, 24  # query q was taken at reference q % 20 (the route loops back at the end)
FAST = ["--model", "stdp", "--features", "16", "--epochs-feat", "8", "--epochs-out", "16", "--quiet"]


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> dict[str, Path]:
    """A tiny synthetic traverse pair of 7x7 8-bit frames, a CSV, ground truth."""
    root = tmp_path_factory.mktemp("frames")
    out = write_frame_pair(root, R, Q, noise=20, seed=0)
    (root / "ref.csv").write_text("Image_name,index\n" + "".join(f"images_{i:05d}.png,{i}\n" for i in range(R)))
    return {**out, "csv": root / "ref.csv"}


@pytest.fixture(scope="module")
def trained(frames, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("map") / "tiny.lensmap"
    assert main(["train", "--reference", str(frames["ref"]), "--csv", str(frames["csv"]), "--out", str(out), *FAST]) == 0
    return out


def test_train_default_is_a_template_map_with_the_paced_matcher(frames, tmp_path):
    out = tmp_path / "t.lensmap"
    assert main(["train", "--reference", str(frames["ref"]), "--csv", str(frames["csv"]), "--out", str(out), "--quiet"]) == 0
    m = mapfile.load(out)
    assert m.kind == "template" and m.matching["kind"] == "paced"
    assert [l.name for l in m.chip.layers] == ["knee", "compress", "place"] and m.shape[2] == R


def test_train_says_when_features_do_not_apply_to_the_map_kind(frames, tmp_path, capsys):
    out = tmp_path / "t.lensmap"
    assert main(["train", "--reference", str(frames["ref"]), "--out", str(out), "--features", "16", "--quiet"]) == 0
    assert "--model stdp" in capsys.readouterr().err and mapfile.load(out).kind == "template"


def _eval_args(frames, map_path, *extra):
    return ["eval", "--map", str(map_path), "--query", str(frames["qry"]), "--reference", str(frames["ref"]),
            "--ground-truth", str(frames["gt"]), *extra]


def test_train_writes_a_loadable_map(trained):
    m = mapfile.load(trained)
    assert m.shape == (49, 16, R)
    assert m.training["seed"] == 0 and m.training["features"] == 16
    assert "place_mean" in m.calibration


def test_train_prints_a_summary_line(frames, tmp_path, capsys):
    out = tmp_path / "m.lensmap"
    loud = [a for a in FAST if a != "--quiet"]
    assert main(["train", "--reference", str(frames["ref"]), "--out", str(out), *loud, "--seed", "3"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[0]
    assert line.startswith("trained 49-16-20") and "fits on Speck2f" in line
    assert mapfile.load(out).map_id in line


def test_map_info_prints_json_with_the_map_id(trained, capsys):
    assert main(["map", "info", str(trained)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["map_id"] == mapfile.load(trained).map_id
    assert info["shape"] == [49, 16, R]


def test_map_check_exit_0_for_a_fitting_map(trained, capsys):
    assert main(["map", "check", str(trained)]) == 0
    assert "fits on Speck2f" in capsys.readouterr().out


def test_map_check_exit_1_for_a_map_that_does_not_fit(tmp_path, capsys):
    # 65 features x 2000 places: more than even a place layer split over every free core holds
    from lensd.core.chip import quantize
    from lensd.core.network import LensNetwork

    rng = np.random.default_rng(0)
    net = LensNetwork(
        w_feat=rng.normal(size=(65, 49)).astype(np.float32),
        w_out=rng.normal(size=(2000, 65)).astype(np.float32),
        thr_feat=np.ones(65, np.float32),
        thr_out=np.ones(2000, np.float32),
    )
    m = mapfile.PlaceMap(network=net, chip=quantize(net), preprocessing=mapfile.Preprocessing(
        sensor_size=(7, 7), roi_origin=(0, 0), roi_cut=(6, 6), stride=1, pixel=(0, 0)),
        places=[mapfile.Place(i) for i in range(2000)])
    mapfile.save(m, tmp_path / "big.lensmap")
    assert main(["map", "check", str(tmp_path / "big.lensmap")]) == 1
    out = capsys.readouterr().out
    assert "does NOT fit" in out and "output" in out
    assert "holds at most 1664 places" in out  # split over every core it can take, still too few


@pytest.mark.parametrize("matcher", ["online", "offline"])
def test_eval_json_and_similarity(frames, trained, tmp_path, capsys, matcher):
    L = 3
    prefix = tmp_path / "sim"
    code = main(_eval_args(frames, trained, "--sequence-length", str(L), "--matcher", matcher, "--json",
                           "--save-similarity", str(prefix)))
    assert code == 0
    out = capsys.readouterr().out.strip().splitlines()
    obj = json.loads(out[-1])
    for key in ("lens", "sad", "sequence_length", "tolerance", "matcher", "numerics", "queries", "references"):
        assert key in obj, key
    assert 0.0 <= obj["lens"]["recall"]["1"] <= 1.0
    assert 0.0 <= obj["sad"]["recall"]["1"] <= 1.0
    assert obj["sad"]["recall"]["1"] >= 0.9  # noise sd 20 on random patterns: SAD is easy
    assert (obj["sequence_length"], obj["tolerance"], obj["matcher"], obj["numerics"]) == (L, 3, matcher, "chip")
    assert (obj["queries"], obj["references"]) == (Q, R)
    cols = R if matcher == "online" else R - L + 1
    for name in ("lens", "sad"):
        sim = np.load(f"{prefix}.{name}.npy")
        assert sim.shape == (Q - L + 1, cols)
        assert np.isfinite(sim).all()


def test_eval_float_numerics_and_the_maps_sequence_length(frames, trained, capsys):
    assert main(_eval_args(frames, trained, "--numerics", "float", "--json", "--tolerance", "0")) == 0
    obj = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert obj["numerics"] == "float"
    assert obj["sequence_length"] == 10  # train's default, stored in the map
    assert obj["tolerance"] == 0


def test_eval_without_reference_has_no_sad(frames, trained, capsys):
    args = ["eval", "--map", str(trained), "--query", str(frames["qry"]), "--ground-truth", str(frames["gt"]),
            "--sequence-length", "2", "--json"]
    assert main(args) == 0
    obj = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "lens" in obj and "sad" not in obj


def _assert_one_line_error(capsys, *needles):
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert "Traceback" not in cap.err and "Traceback" not in cap.out
    assert len(err.splitlines()) == 1, err
    assert err.startswith("lensd: ")
    for n in needles:
        assert n in err


@pytest.mark.parametrize("damage", ["garbage", "flipped-byte", "truncated", "empty"])
def test_corrupt_map_exit_65_one_line_no_traceback(frames, trained, tmp_path, capsys, damage):
    data = trained.read_bytes()
    bad = tmp_path / "bad.lensmap"
    if damage == "garbage":
        bad.write_bytes(b"this is not a map\n" * 10)
    elif damage == "flipped-byte":
        b = bytearray(data)
        b[len(b) // 2] ^= 0x40
        bad.write_bytes(bytes(b))
    elif damage == "truncated":
        bad.write_bytes(data[: len(data) // 2])
    else:
        bad.write_bytes(b"")
    for argv in (["map", "info", str(bad)], ["map", "check", str(bad)], _eval_args(frames, bad, "--json")):
        assert main(argv) == EX_DATAERR
        _assert_one_line_error(capsys, "bad.lensmap")


def test_missing_map_file_exit_65(tmp_path, capsys):
    assert main(["map", "info", str(tmp_path / "nope.lensmap")]) == EX_DATAERR
    _assert_one_line_error(capsys, "nope.lensmap")


def test_eval_transposed_ground_truth_exit_65(frames, trained, tmp_path, capsys):
    np.save(tmp_path / "gt_t.npy", np.load(frames["gt"]).T)
    args = ["eval", "--map", str(trained), "--query", str(frames["qry"]), "--ground-truth", str(tmp_path / "gt_t.npy")]
    assert main(args) == EX_DATAERR
    _assert_one_line_error(capsys, "transpose")


def test_train_missing_reference_dir_exit_65(tmp_path, capsys):
    assert main(["train", "--reference", str(tmp_path / "none"), "--out", str(tmp_path / "m.lensmap"), "--quiet"]) == EX_DATAERR
    _assert_one_line_error(capsys, "none")
    assert not (tmp_path / "m.lensmap").exists()


# ----- the real Brisbane run (shared data only) --------------------------------------------------


@pytest.mark.slow
@pytest.mark.skipif(not BRISBANE.is_dir(), reason=f"Brisbane Event VPR data not available ({BRISBANE} absent)")
def test_brisbane_train_and_eval_reach_the_papers_recall(tmp_path, capsys):
    """49-63-641 on sunset2 -> sunset1, L=30, ±3 strict, online matcher, chip numerics (~20 s)."""
    out = tmp_path / "brisbane.lensmap"
    assert main(["train", "--reference", str(BRISBANE / "sunset2"), "--csv", str(BRISBANE / "sunset2.csv"),
                 "--model", "stdp", "--features", "63", "--out", str(out), "--quiet"]) == 0
    assert mapfile.load(out).shape == (49, 63, 641)
    capsys.readouterr()
    assert main(["eval", "--map", str(out), "--query", str(BRISBANE / "sunset1"), "--csv", str(BRISBANE / "sunset1.csv"),
                 "--ground-truth", str(BRISBANE / "ground_truth_sunset2_sunset1.npy"),
                 "--sequence-length", "30", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (obj["queries"], obj["references"], obj["tolerance_mode"]) == (724, 641, "strict")
    assert obj["lens"]["recall"]["1"] >= 0.85, obj["lens"]


@pytest.mark.skipif(not BRISBANE.is_dir(), reason=f"Brisbane data not available ({BRISBANE} absent)")
def test_brisbane_default_template_map_beats_sad_with_the_maps_own_matcher(tmp_path, capsys):
    """The default map kind on sunset2 -> sunset1, L=10, chip numerics, matcher auto (paced)."""
    out = tmp_path / "t.lensmap"
    assert main(["train", "--reference", str(BRISBANE / "sunset2"), "--csv", str(BRISBANE / "sunset2.csv"),
                 "--out", str(out), "--quiet"]) == 0
    assert mapfile.load(out).kind == "template"
    capsys.readouterr()
    assert main(["eval", "--map", str(out), "--query", str(BRISBANE / "sunset1"), "--csv", str(BRISBANE / "sunset1.csv"),
                 "--reference", str(BRISBANE / "sunset2"), "--reference-csv", str(BRISBANE / "sunset2.csv"),
                 "--ground-truth", str(BRISBANE / "ground_truth_sunset2_sunset1.npy"),
                 "--sequence-length", "10", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert obj["lens"]["recall"]["1"] >= 0.9 and obj["lens"]["recall"]["1"] > obj["sad"]["recall"]["1"], obj


@pytest.mark.skipif(not (DATA / "lens-models").is_dir() or not BRISBANE.is_dir(),
                    reason=f"LENS models / Brisbane data not available ({DATA} absent)")
def test_map_import_with_reference_frames_calibrates_the_imported_map(tmp_path, capsys):
    out = tmp_path / "s2.lensmap"
    rc = main(["map", "import", str(DATA / "lens-models" / "sunset2_LENS_IN49_FN63_DB641.pth"), "--out", str(out),
               "--reference", str(BRISBANE / "sunset2"), "--csv", str(BRISBANE / "sunset2.csv")])
    assert rc == 0
    m = mapfile.load(out)
    assert m.shape == (49, 63, 641)
    assert m.calibration["place_mean"].shape == (641,) and float(m.calibration["place_std"].min()) > 0
    assert "fits on Speck2f" in capsys.readouterr().out


def test_train_with_auto_features_takes_as_many_as_fit(frames, tmp_path, capsys):
    out = tmp_path / "auto.lensmap"
    assert main(["train", "--reference", str(frames["ref"]), "--out", str(out), "--model", "stdp", "--epochs-feat", "4",
                 "--epochs-out", "8", "--quiet"]) == 0
    m = mapfile.load(out)
    assert m.shape[1] == 200  # few places: the 200-feature cap binds, not the chip
    assert main(["map", "check", str(out)]) == 0


def test_eval_track_json_has_the_track_beside_the_raw_matcher(frames, trained, capsys):
    pytest.importorskip("filterpy", reason="the pose track needs filterpy (pip install 'lensd[track]')")
    assert main(_eval_args(frames, trained, "--sequence-length", "2", "--json", "--track")) == 0
    obj = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    t = obj["track"]
    assert set(t) >= {"recall_at_1", "error_places", "lost_fraction"} and set(t["error_places"]) == {"mean", "p95"}
    assert 0.0 <= t["recall_at_1"] <= 1.0 and 0.0 <= t["lost_fraction"] <= 1.0
    assert "error_m" not in t  # the tiny map's places have no positions
    # the raw matcher's along-route figures sit beside its Recall@N, and agree with it
    assert obj["lens"]["error_places"]["p95"] >= obj["lens"]["error_places"]["mean"] >= 0


def test_train_loop_marks_a_closed_route_for_the_pose_track(frames, tmp_path):
    from lensd.core import track

    out = tmp_path / "loop.lensmap"
    assert main(["train", "--reference", str(frames["ref"]), "--csv", str(frames["csv"]), "--out", str(out), "--loop", *FAST]) == 0
    m = mapfile.load(out)
    assert m.matching["loop"] is True and track.Route.from_map(m).loop


def test_the_host_guard_fails_a_test_that_writes_to_the_users_home() -> None:
    """issue 19: the guard in conftest.py is itself tested: a test writing into ~ fails."""
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    from conftest import _REAL_HOME

    here = Path(__file__).resolve().parent
    probe = textwrap.dedent(f"""
        import os, subprocess, sys
        from pathlib import Path
        REAL = {_REAL_HOME!r}

        def test_in_process_write_to_home():
            p = Path(REAL) / ".lensd-guard-probe"
            try:
                p.write_text("x")
            finally:
                p.unlink(missing_ok=True)

        def test_child_sees_a_throwaway_home():
            out = subprocess.run([sys.executable, "-c", "import os; print(os.path.expanduser('~'))"],
                                 capture_output=True, text=True).stdout.strip()
            assert out != REAL

        def test_a_child_writing_to_home():
            subprocess.run([sys.executable, "-c", f"open({{REAL!r}} + '/.lensd-guard-probe2', 'w').close(); "
                            f"import os; os.unlink({{REAL!r}} + '/.lensd-guard-probe2')"], check=True)

        def test_a_write_into_tmp_is_fine(tmp_path):
            (tmp_path / "ok").write_text("x")
    """)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "conftest.py").write_text((here / "conftest.py").read_text())
        import shutil

        shutil.copytree(here / "hostguard", Path(d) / "hostguard")
        (Path(d) / "test_probe.py").write_text(probe)
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfE", d],
                           capture_output=True, text=True, timeout=120, cwd=d,
                           env=dict(__import__("os").environ, PYTHONPATH=str(here.parent),
                                    LENSD_TEST_GUARD_LOG=str(Path(d) / "hits.log")))  # its own log, not ours
    out = r.stdout + r.stderr
    assert "touched the host" in out and "test_in_process_write_to_home" in out, out[-2000:]
    assert "test_a_child_writing_to_home" in out and ".lensd-guard-probe2" in out, out[-2000:]
    assert "2 error" in out and "4 passed" in out, out[-2000:]  # the guard fails them at teardown


def test_eval_matches_csv_and_paper_gt_mode(frames, trained, tmp_path, capsys):
    import csv as _csv

    out = tmp_path / "matches.csv"
    assert main(_eval_args(frames, trained, "--json", "--sequence-length", "2", "--matches", str(out))) == 0
    obj = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = list(_csv.DictReader(out.open()))
    assert list(rows[0]) == ["query", "method", "best_place", "score", "margin", "correct", "ground_truth"]
    gt = np.load(frames["gt"])
    lens = [r for r in rows if r["method"] == "lens"]
    assert {r["method"] for r in rows} == {"lens", "sad"} and len(lens) == len(gt) - 1  # warm-up row cut
    assert [int(r["query"]) for r in lens] == list(range(1, len(gt)))
    for r in lens:
        assert r["ground_truth"] == ";".join(str(j) for j in np.flatnonzero(gt[int(r["query"])]))
        assert float(r["margin"]) >= 0
    # Recall@1 from the rows is the table's
    assert np.mean([r["correct"] == "1" for r in lens]) == pytest.approx(obj["lens"]["recall"]["1"], abs=1e-4)
    # the paper's convention: never above lensd's reading, and its rows agree with its own R@1
    assert main(_eval_args(frames, trained, "--json", "--sequence-length", "2", "--gt-mode", "paper",
                           "--matches", str(out))) == 0
    paper = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert paper["gt_mode"] == "paper"
    assert paper["lens"]["recall"]["1"] <= obj["lens"]["recall"]["1"]
    lens = [r for r in _csv.DictReader(out.open()) if r["method"] == "lens"]
    assert np.mean([r["correct"] == "1" for r in lens]) == pytest.approx(paper["lens"]["recall"]["1"], abs=1e-4)
