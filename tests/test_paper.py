"""The README's main job: the paper's three examples end to end, as the console script runs it."""

from __future__ import annotations

import csv

import matplotlib.image as mpimg
import numpy as np

from perfect_control.cli.main import main


def test_reproduce_paper_writes_figures_and_a_truthful_summary(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["reproduce-paper", "--out", str(out), "--steps", "10"]) == 0
    printed = capsys.readouterr().out
    for name in "ABC":
        assert f"example {name}" in printed
    pngs = sorted(out.glob("fig*.png"))
    assert [p.name[:4] for p in pngs] == [f"fig{i}" for i in range(1, 7)]
    for p in pngs:
        img = mpimg.imread(p)
        assert img.shape[0] > 200 and img.shape[1] > 200 and img.std() > 0.01  # not blank
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["example"] for r in rows] == ["A", "B", "C"]
    for r in rows:
        assert float(r["zero_ref_max_output"]) <= 1e-12  # deadbeat after d steps
        assert float(r["projection_error"]) <= 1e-12  # settles at the projection of y_ref
        assert float(r["reference_gap"]) > 1e-3  # Theorem 1: y_ref itself is not reached
        assert int(r["deadbeat_steps"]) >= int(r["delay"])
        assert r["theorem_conditions"] == "True"
    assert "rank CB" in (out / "summary.txt").read_text()
    assert np.isfinite([float(r["max_pole_magnitude"]) for r in rows]).all()
