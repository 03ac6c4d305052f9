"""`lensd demo-data`: a route pair a user can look at, evaluate and run, from nothing."""
from __future__ import annotations

import json

import numpy as np

from lensd.cli import main as cli
from lensd.io import mapfile
from lensd.io.eventfiles import read_events


def test_demo_data_writes_a_route_that_evaluates(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli.main(["demo-data", str(out), "--seconds", "40", "--seed", "4"]) == 0
    m = mapfile.load(out / "demo.lensmap")
    gt = np.load(out / "ground_truth.npy")
    assert gt.shape[1] == m.shape[2] and m.shape[0] == 100
    assert all(p.position is not None for p in m.places)
    ev = read_events(out / "query.npz")
    assert len(ev) > 0 and ev["t"].max() > 30_000_000
    capsys.readouterr()
    rc = cli.main(["eval", "--map", str(out / "demo.lensmap"), "--query", str(out / "query"), "--csv", str(out / "query.csv"),
                   "--reference", str(out / "reference"), "--reference-csv", str(out / "reference.csv"),
                   "--ground-truth", str(out / "ground_truth.npy"), "--tolerance", "2", "--sequence-length", "4", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    chance = 5 / m.shape[2]  # +/-2 places
    assert res["lens"]["recall"]["1"] > 3 * chance
    assert res["sad"]["recall"]["1"] < 1.0
