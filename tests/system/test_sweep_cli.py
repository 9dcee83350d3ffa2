"""scripts/sweep measures the decay of the elastic oscillation."""
import json
import math

import numpy as np
import pytest

from flexarm_tools.sim.sweep import decay, main


def test_decay_rate_of_an_exponential():
    t = np.linspace(0, 30, 3001)
    E = 2.0 * np.exp(-0.3 * t) * (1 + 0.5 * np.cos(2 * math.pi * 5 * t) ** 2)
    _, _, sigma = decay(t, E)
    assert sigma == pytest.approx(0.3, rel=0.02)


def test_sweep_runs_and_orders_the_damping(tmp_path):
    """More D_Delta damps faster; D_Delta = 0 (law 3.2 without damping injection) does not."""
    rc = main(["--scenario", "paper-3.2-constant", "--param", "D_Delta_factor=0,0.1,0.3",
               "--duration", "20", "--rate", "1000", "--discretization", "sampled",
               "--out", str(tmp_path)])
    assert rc == 0
    rows = _sweep_json(tmp_path / "sweep.json")["rows"]
    rates = [r["decay_rate_per_s"] for r in rows]
    assert abs(rates[0]) < 0.01 < rates[1] < rates[2]
    assert (tmp_path / "decay.png").stat().st_size > 1000
    assert main(["--param", "nope=1", "--out", str(tmp_path)]) == 2


def _sweep_json(path):
    """sweep.json read as strict JSON (jq, JavaScript): no bare NaN or Infinity."""
    def refuse(name):
        raise ValueError(f"{path}: not strict JSON ({name})")
    return json.loads(path.read_text(), parse_constant=refuse)


def _rows(path):
    import csv
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_two_axes_give_maps_and_resume_runs_only_what_is_missing(tmp_path, capsys):
    args = ["--scenario", "paper-3.2-constant", "--param", "eps=1e-6:1e-4:3:log",
            "--param", "beta=1e-3,1", "--duration", "3", "--rate", "1000",
            "--discretization", "sampled", "--workers", "2", "--no-progress",
            "--out", str(tmp_path)]
    assert main(args) == 0
    rows = _rows(tmp_path / "sweep.csv")
    assert sorted(int(r["id"]) for r in rows) == list(range(6))
    for key in ("decay_rate_per_s", "theta_err_rms_last_half", "diverged"):
        for ext in ("png", "svg"):
            assert (tmp_path / f"map_{key}.{ext}").stat().st_size > 1000
    # a sweep killed after 4 tasks: --resume runs the other 2 and keeps the finished rows
    kept = rows[:4]
    with open(tmp_path / "sweep.csv", "w") as fh:
        fh.write(",".join(rows[0].keys()) + "\n")
        for r in kept:
            fh.write(",".join(r.values()) + "\n")
    capsys.readouterr()
    assert main(args + ["--resume"]) == 0
    assert "6 tasks (2 to run)" in capsys.readouterr().err
    again = _rows(tmp_path / "sweep.csv")
    assert sorted(int(r["id"]) for r in again) == list(range(6))
    assert again[:4] == kept
    # --resume with other options is refused (it would mix two sweeps in one file)
    assert main(args[:-2] + ["--param", "D_Delta_factor=0.1", "--out", str(tmp_path),
                             "--resume"]) == 2


def test_draws_of_model_mismatch_give_a_robustness_summary(tmp_path):
    """Small mismatch in the masses keeps law 3.2 stable at 1 kHz sampled (3 s runs); the summary
    counts what the rows say."""
    rc = main(["--scenario", "paper-3.2-sine", "--draws", "4", "--seed", "3",
               "--mismatch", "masses=±5%", "--duration", "3", "--rate", "1000",
               "--discretization", "sampled", "--workers", "2", "--no-progress",
               "--out", str(tmp_path)])
    assert rc == 0
    out = _sweep_json(tmp_path / "sweep.json")
    rows = out["rows"]
    assert len(rows) == 4 and {r["draw"] for r in rows} == {0, 1, 2, 3}
    assert out["robustness"]["stable"] == sum(not r["diverged"] for r in rows)
    assert all(0.95 <= r["mismatch_link1_density"] <= 1.05 for r in rows)
    assert (tmp_path / "robustness.png").stat().st_size > 1000


def test_bad_options_are_one_line_errors(tmp_path, capsys):
    for bad in (["--param", "eps=1:2"], ["--mismatch", "M9=±5%", "--draws", "2"],
                ["--mismatch", "M1=±5%"], ["--param", "eps=1,2", "--param", "eps=3"]):
        assert main(bad + ["--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("sweep: ")
    # options argparse itself refuses: one line too, not the usage block first
    for bad in (["--worker-timeout", "abc"], ["--draws", "x"], ["--no-such-option"]):
        with pytest.raises(SystemExit) as exc:
            main(bad + ["--out", str(tmp_path)])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("scripts/sweep: "), err


def test_a_task_that_fails_is_an_error_not_an_unstable_draw(tmp_path, capsys, monkeypatch):
    """Workers that cannot read the scenario (here: removed after the sweep checked it, as on a
    machine without the file) give no result: error rows without a verdict, left out of the
    robustness share, exit 1 after writing everything; --resume runs them again."""
    import shutil

    from flexarm_msgs_cfg.params import SCENARIO_DIR
    from flexarm_tools.sim import sweep
    scen = tmp_path / "mine.yaml"
    shutil.copy(SCENARIO_DIR / "paper-3.2-sine.yaml", scen)
    hidden = tmp_path / "hidden.yaml"
    real_cluster = sweep.local_cluster

    def cluster_without_the_file(workers=None):
        scen.rename(hidden)          # checked by the sweep already, gone for the workers
        return real_cluster(workers)
    monkeypatch.setattr(sweep, "local_cluster", cluster_without_the_file)
    out = tmp_path / "out"
    args = ["--scenario", str(scen), "--draws", "4", "--seed", "3", "--mismatch", "masses=±1%",
            "--duration", "3", "--rate", "1000", "--discretization", "sampled",
            "--workers", "2", "--no-progress", "--curves", "0", "--out", str(out)]
    assert main(args) == 1
    err = capsys.readouterr().err
    rows = _rows(out / "sweep.csv")
    assert sorted(int(r["id"]) for r in rows) == [0, 1, 2, 3]
    for r in rows:
        assert "mine.yaml" in r["error"] and "\n" not in r["error"]
        assert r["diverged"] == "" and r["stopped"] == ""        # no verdict: not a run
        assert r["mismatch_Mp"] != ""                            # which draw it was
    summary = _sweep_json(out / "sweep.json")["robustness"]
    assert summary["draws"] == 0 and summary["failed"] == 4
    assert summary["stable_fraction"] is None          # no draw finished: no share (was NaN)
    assert "stable in" not in summary["text"] and "4 tasks failed" in summary["text"]
    last = err.strip().splitlines()[-1]
    assert last.startswith("sweep: 4 of 4 tasks failed") and "mine.yaml" in last
    # the file back: --resume runs the failed tasks again, one row per task, the share of the
    # runs themselves
    monkeypatch.setattr(sweep, "local_cluster", real_cluster)
    hidden.rename(scen)
    assert main(args + ["--resume"]) == 0
    assert "4 tasks (4 to run)" in capsys.readouterr().err
    rows = _rows(out / "sweep.csv")
    assert sorted(int(r["id"]) for r in rows) == [0, 1, 2, 3]
    assert all(r["error"] == "" and r["diverged"] in ("True", "False") for r in rows)
    summary = _sweep_json(out / "sweep.json")["robustness"]
    assert summary["failed"] == 0 and summary["draws"] == 4
    assert summary["stable"] == sum(r["diverged"] == "False" for r in rows)


def test_draws_over_a_grid_give_one_robustness_line_per_point(tmp_path, capsys):
    """docs/analysis.md §3: 'the share of random delays each command kind survives'. Two periods
    of command delay at 1 kHz: plain effort diverges, the feedback command does not (§2)."""
    rc = main(["--scenario", "paper-3.2-sine", "--param", "command=effort,feedback",
               "--param", "delay_periods=2", "--draws", "2", "--latency", "late_fraction=0:0.05",
               "--duration", "2", "--rate", "1000", "--discretization", "sampled",
               "--workers", "2", "--no-progress", "--curves", "0", "--out", str(tmp_path)])
    assert rc == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "draws with" in ln]
    assert lines == [
        "sweep: command=effort: stable in 0 % of 2 draws with late_fraction in [0, 0.05]",
        "sweep: command=feedback: stable in 100 % of 2 draws with late_fraction in [0, 0.05]",
        "sweep: pooled over 2 grid points: stable in 50 % of 4 draws with late_fraction in "
        "[0, 0.05]"]
    summary = _sweep_json(tmp_path / "sweep.json")["robustness"]
    assert [p["point"]["command"] for p in summary["points"]] == ["effort", "feedback"]
    for ext in ("png", "svg"):
        assert (tmp_path / f"robustness.{ext}").stat().st_size > 1000


def test_resume_on_a_full_disk_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    """--resume rewrites a sweep.csv of the earlier layout before it runs anything; a full disk
    then is one line naming the file, exit 2, and no sweep.csv.tmp (it was a traceback)."""
    import errno
    import os
    text = "id,draw,diverged,error\n0,0,False,\n"
    (tmp_path / "sweep.csv").write_text(text)

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "fsync", full)
    args = ["--scenario", "paper-3.2-constant", "--param", "eps=1e-6,1e-5", "--duration", "0.1",
            "--no-progress", "--resume", "--out", str(tmp_path)]

    def one_line():
        err = capsys.readouterr().err.strip().splitlines()
        err = [ln for ln in err if "pre-flight" not in ln]
        assert len(err) == 1, err
        return err[0]
    capsys.readouterr()
    assert main(args) == 2
    line = one_line()
    assert line.startswith("sweep: --resume: ") and str(tmp_path / "sweep.csv") in line
    assert "No space left on device" in line
    assert (tmp_path / "sweep.csv").read_text() == text
    assert not (tmp_path / "sweep.csv.tmp").exists()
    # a directory the sweep cannot write in: its spec is the first file written
    import pathlib
    real_write = pathlib.Path.write_text

    def read_only(self, *a, **kw):
        if self.name == "sweep_spec.json":
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        return real_write(self, *a, **kw)
    monkeypatch.setattr(pathlib.Path, "write_text", read_only)
    (tmp_path / "sweep_spec.json").unlink()
    assert main(args) == 2
    line = one_line()
    assert str(tmp_path / "sweep_spec.json") in line and "Read-only file system" in line
