"""scripts/plot on whole runs (flexarm_tools.recording.plot): the report's figure set, the
summary and the animation from a run directory and from an MCAP. The system tier: each renders
every figure of a 1.5 s run (seconds each, the animation most); the loaders, the summary's pieces
and the arm shape are unit tests (tests/unit/test_plot.py), whose run fixture these share."""
from __future__ import annotations

import json
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))   # the plot tests' run
from test_plot import FIGURES, sim_run, write_mcap  # noqa: E402,F401  (sim_run: a fixture)


def test_plot_writes_valid_figures_summary_and_animation(sim_run, tmp_path, capsys):
    from PIL import Image
    from flexarm_tools.recording import plot
    run_dir, log, _ = sim_run
    out = tmp_path / "plots"
    assert plot.main([str(run_dir), "--out", str(out), "--animate", "--fps", "10"]) == 0
    printed = capsys.readouterr().out.split()
    for stem in FIGURES:
        png, svg = out / f"{stem}.png", out / f"{stem}.svg"
        assert str(png) in printed and str(svg) in printed
        with Image.open(png) as im:
            im.verify()
        with Image.open(png) as im:
            assert im.format == "PNG" and im.size[0] > 300
        root = ET.parse(svg).getroot()
        assert root.tag.endswith("svg")
        assert "paper-3.1-constant" in svg.read_text()      # the title names the scenario
    with Image.open(out / "arm.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames > 1
        assert gif.n_frames == round(10 * 1.5)
    s = json.loads((out / "summary.json").read_text())
    header, csv = plot.read_csv(run_dir / "run.csv")
    for j in ("tau1", "tau2"):
        col = csv[:, header.index(j)]
        i = int(np.argmax(np.abs(col)))
        assert abs(s["peak_torque"][j]["value"]) == np.abs(col).max()
        assert s["peak_torque"][j]["t"] == csv[i, 0]
    assert s["scenario"] == "paper-3.1-constant" and s["law"] == "3.1"
    assert s["discretization"] == "sampled" and s["rate_hz"] == 1000.0
    assert s["samples"] == len(csv)
    half = csv[len(csv) // 2:]
    rms = math.sqrt(np.mean((half[:, header.index("theta1")] - half[:, header.index("theta_d1")])
                            ** 2))
    assert s["rms_error_last_half"]["theta1"] == pytest.approx(rms, rel=1e-12)
    assert s["delta_d_end"]["exact_minus_Kinv_g_delta"] == pytest.approx(
        [-0.16630, -0.0061407, -0.0055540, -0.000075043], rel=2e-4)
    assert set(s["settling"]) == {"delta11", "delta12", "delta21", "delta22"}
    txt = (out / "summary.txt").read_text()
    assert "peak torque" in txt and "(3.52)" in txt

def test_default_out_dir_is_run_dir_plots(sim_run, capsys):
    from flexarm_tools.recording import plot
    run_dir, _, _ = sim_run
    assert plot.main([str(run_dir / "run.csv")]) == 0
    assert (run_dir / "plots" / "torques.svg").is_file()
    assert not (run_dir / "plots" / "arm.gif").exists()
    assert plot.main([str(run_dir / "nothing.csv")]) == 2

def test_plot_from_mcap(sim_run, tmp_path, capsys):
    from flexarm_tools.recording import plot
    _, log, _ = sim_run
    d = tmp_path / "bag"
    d.mkdir()
    write_mcap(d / "run.mcap", log)
    assert plot.main([str(d)]) == 0
    assert (d / "plots" / "elastic_energy.png").is_file()
    s = json.loads((d / "plots" / "summary.json").read_text())
    assert s["source"]["format"] == "mcap"
    assert s["peak_torque"]["tau1"]["value"] == log[np.argmax(np.abs(log[:, 19])), 19]
