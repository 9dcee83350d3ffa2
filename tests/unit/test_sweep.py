"""The pieces of scripts/sweep that need no cluster: value ranges, the task list, draws of model
mismatch, the decay rate and the robustness summary."""
import math

import numpy as np
import pytest

from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.robot import load_robot
from flexarm_tools.sim.sweep import (make_specs, parse_mismatch, parse_param, parse_values,
                                     robustness)
from flexarm_tools.sim.sweep_tasks import decay, perturbed_model


def test_decay_rate_of_an_exponential():
    t = np.linspace(0, 30, 3001)
    E = 2.0 * np.exp(-0.3 * t) * (1 + 0.5 * np.cos(2 * math.pi * 5 * t) ** 2)
    _, _, sigma = decay(t, E)
    assert sigma == pytest.approx(0.3, rel=0.02)


def test_value_lists_and_ranges():
    assert parse_values("eps", "1e-6,1e-5") == [1e-6, 1e-5]
    assert parse_values("beta", "0:1:5") == pytest.approx([0, 0.25, 0.5, 0.75, 1])
    assert parse_values("eps", "1e-6:1e-4:3:log") == pytest.approx([1e-6, 1e-5, 1e-4])
    assert parse_values("command", "effort,feedback") == ["effort", "feedback"]
    for bad in ("1:2", "1:2:0", "0:1:3:log", "a,b", "1:2:3:cubic", "-1", "nan"):
        with pytest.raises(ParameterError):
            parse_values("eps", bad)
    with pytest.raises(ParameterError):
        parse_values("command", "plain")
    with pytest.raises(ParameterError, match="not one of"):
        parse_param("epsilon=1")


def test_task_list_is_the_product_of_grid_and_draws_with_common_random_numbers():
    grid = [parse_param("eps=1e-6,1e-5,1e-4"), parse_param("beta=1e-3,1")]
    mm = [parse_mismatch("masses=±20%"), parse_mismatch("f_mode11=+-5%")]
    specs = make_specs("paper-3.2-constant", {}, grid, 4, 7, mm)
    assert [s["id"] for s in specs] == list(range(3 * 2 * 4))
    # the same draw perturbs the model the same way at every grid point ...
    by_draw = {}
    for s in specs:
        by_draw.setdefault(s["draw"], []).append(s["mismatch"])
    for d, ms in by_draw.items():
        assert all(m == ms[0] for m in ms)
    # ... within the stated spread, and a rerun with the same seed gives the same list
    for s in specs:
        for name, f in s["mismatch"].items():
            assert (0.95 if name == "f_mode11" else 0.8) <= f <= (1.05 if name == "f_mode11"
                                                                  else 1.2)
        assert set(s["mismatch"]) == {"link1_density", "link2_density", "Mh1", "Mh2", "Mp",
                                      "f_mode11"}
    assert make_specs("paper-3.2-constant", {}, grid, 4, 7, mm) == specs
    assert make_specs("paper-3.2-constant", {}, grid, 4, 8, mm) != specs
    with pytest.raises(ParameterError):
        parse_mismatch("masses=±120%")
    with pytest.raises(ParameterError, match="not a robot entry"):
        parse_mismatch("M3=±10%")


def test_perturbed_model_is_the_robot_file_with_that_entry_changed():
    m = load_robot()
    same = perturbed_model(m, {})
    q = np.array([-1.2, 0.7, 0.01, -0.002, 0.003, 0.0004])
    np.testing.assert_array_equal(same.H(q), m.H(q))
    # k_1j = omega_1j^2 M1 (appendix 6): 10 % more link mass is 10 % stiffer modes of link 1
    heavy = perturbed_model(m, {"M1": 1.1})
    np.testing.assert_allclose(heavy.K[:2], 1.1 * m.K[:2], rtol=1e-12)
    np.testing.assert_allclose(heavy.K[2:], m.K[2:], rtol=1e-12)
    # twice the frequency is four times the stiffness
    stiff = perturbed_model(m, {"f_mode22": 2.0})
    assert stiff.K[3] == pytest.approx(4 * m.K[3], rel=1e-12)
    # a denser link 1: its mass, inertia and modal integrals all scale together
    dense = perturbed_model(m, {"link1_density": 1.1})
    for k in ("rho", "M", "Jo"):
        assert getattr(dense.link1, k) == pytest.approx(1.1 * getattr(m.link1, k))
    assert dense.link1.v == pytest.approx(tuple(1.1 * v for v in m.link1.v))
    assert dense.link1.phi_e == m.link1.phi_e and dense.link2 == m.link2
    # more payload: more gravity torque at the shoulder when the arm is horizontal
    q0 = np.zeros(6)
    assert abs(perturbed_model(m, {"Mp": 2.0}).g(q0)[0]) > abs(m.g(q0)[0])


def test_robustness_summary_counts_the_stable_draws():
    rows = [{"diverged": False}] * 97 + [{"diverged": True}] * 3
    s = robustness(rows, [parse_mismatch("masses=±20%")])
    assert s["stable"] == 97 and s["stable_fraction"] == 0.97
    assert s["text"] == "stable in 97 % of 100 draws with ±20 % in masses"


def test_draws_of_the_latency_model():
    """--latency NAME=lo:hi: each draw picks the latency model's entries (a whole number of
    periods of fixed delay) and the seed of its lateness, the same at every grid point."""
    from flexarm_tools.sim.sweep import parse_latency_draw
    grid = [parse_param("command=effort,feedback")]
    lat = [parse_latency_draw("delay_periods=0:20"), parse_latency_draw("late_fraction=0:0.3")]
    specs = make_specs("paper-3.2-sine", {}, grid, 6, 2, [], lat)
    assert len(specs) == 12
    for s in specs:
        d = s["latency"]
        assert d["command"] in ("effort", "feedback")
        assert isinstance(d["delay_periods"], int) and 0 <= d["delay_periods"] <= 20
        assert 0.0 <= d["late_fraction"] <= 0.3
    by_draw = {}
    for s in specs:
        key = {k: v for k, v in s["latency"].items() if k != "command"}
        by_draw.setdefault(s["draw"], []).append((key, s["seed"]))
    assert all(v[0] == v[1] for v in by_draw.values())
    assert len({v[0][1] for v in by_draw.values()}) == 6          # a seed of its own per draw
    for bad in ("delay_periods=5", "late_fraction=0:2", "jitter=0:1", "delay_periods=3:1",
                "delay_periods=0.5:0.7", "delay_periods=0:2.5"):
        with pytest.raises(ParameterError):
            parse_latency_draw(bad)
    assert robustness([{"diverged": False}], [], lat)["text"] == (
        "stable in 100 % of 1 draws with delay_periods in [0, 20], late_fraction in [0, 0.3]")


def test_failed_tasks_are_not_draws():
    """A task with no result (its `error`) is neither stable nor unstable: counted apart."""
    rows = ([{"diverged": False}] * 3 + [{"diverged": True}]
            + [{"id": 9, "error": "task lost: KilledWorker: ..."}] * 2)
    s = robustness(rows, [parse_mismatch("masses=±20%")])
    assert (s["draws"], s["stable"], s["failed"]) == (4, 3, 2)
    assert s["text"] == "stable in 75 % of 4 draws with ±20 % in masses; 2 tasks failed"
    s = robustness(rows[-2:], [parse_mismatch("masses=±20%")])
    assert s["draws"] == 0 and "stable in" not in s["text"] and "2 tasks failed" in s["text"]


def test_an_exception_in_a_task_is_its_error_row():
    from flexarm_tools.sim.sweep import execute

    def task(spec):
        if spec["id"] == 1:
            raise OSError("scenario.yaml: permission denied\n(second line)")
        return {"id": spec["id"], "diverged": True, "error": ""}
    specs = make_specs("paper-3.2-constant", {}, [parse_param("eps=1e-6,1e-5")], 0, 0, [])
    rows = []
    execute(specs, rows.append, None, func=task)
    assert rows[0] == {"id": 0, "diverged": True, "error": ""}     # a run that diverged: a result
    assert rows[1] == {"id": 1, "draw": 0, "param_eps": 1e-5,
                       "error": "OSError: scenario.yaml: permission denied (second line)"}


def test_resume_drops_failed_rows_and_reads_the_earlier_layout(tmp_path):
    """--resume runs the failed tasks again (their rows go, one row per id stays) and reads a
    file of the earlier layout, whose `error` was why the run stopped (a result)."""
    import csv

    from flexarm_tools.sim.sweep import prepare_resume
    keys = ["id", "draw", "diverged", "stop_reason", "error"]
    f = tmp_path / "sweep.csv"
    f.write_text("id,draw,diverged,error\n0,0,True,run stopped at t = 0 s\n1,0,False,\n")
    assert prepare_resume(f, keys) == {0, 1}
    with open(f, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0] == {"id": "0", "draw": "0", "diverged": "True",
                       "stop_reason": "run stopped at t = 0 s", "error": ""}
    with open(f, "a") as fh:
        fh.write("2,0,,,task lost: KilledWorker\n3,0,False,,\n")
    assert prepare_resume(f, keys) == {0, 1, 3}
    assert [r["id"] for r in csv.DictReader(open(f, newline=""))] == ["0", "1", "3"]
    assert not (tmp_path / "sweep.csv.tmp").exists()
    # the earlier layout's failed tasks (no figures of a run, or 'task lost') run again too
    g = tmp_path / "old.csv"
    g.write_text("id,draw,diverged,stopped,wall_s,error\n"
                 "0,0,True,True,0.8,run stopped at t = 0.1 s\n"
                 "1,0,True,True,,FileNotFoundError: no such scenario\n"
                 "2,0,True,True,,task lost: KilledWorker\n3,0,False,False,0.7,\n")
    assert prepare_resume(g, keys + ["stopped", "wall_s"]) == {0, 3}
    rows = {r["id"]: r for r in csv.DictReader(open(g, newline=""))}
    assert rows["0"]["stop_reason"] == "run stopped at t = 0.1 s" and rows["0"]["error"] == ""
    # ... also in a file without the figures' columns (no wall_s): the exception's own line
    # ('NameError: ...') or 'task lost:' says it was no run; an empty t_end too
    h = tmp_path / "no_wall_s.csv"
    h.write_text("id,draw,diverged,stopped,error\n"
                 "0,0,True,True,run stopped at t = 0.1 s (sample 100): plant: H(q) indefinite\n"
                 "1,0,True,True,FileNotFoundError: no such scenario\n"
                 "2,0,True,True,task lost: KilledWorker: worker died\n3,0,False,False,\n"
                 "4,0,True,True,ParameterError: eps: must be >= 0\n")
    assert prepare_resume(h, keys + ["stopped"]) == {0, 3}
    rows = {r["id"]: r for r in csv.DictReader(open(h, newline=""))}
    assert rows["0"]["stop_reason"].startswith("run stopped at t = 0.1 s")
    assert rows["0"]["error"] == "" and rows["0"]["diverged"] == "True"
    e = tmp_path / "no_t_end.csv"
    e.write_text("id,draw,diverged,t_end,error\n0,0,True,0.1,run stopped at t = 0.1 s\n"
                 "1,0,True,,the worker could not start\n")
    assert prepare_resume(e, keys + ["t_end"]) == {0}


def test_robustness_per_grid_point(tmp_path):
    """With parameters swept together with draws, each grid point gets its own share (a share
    pooled over the command kinds says nothing about either), in the grid's order, and the
    figure one column of draws per point."""
    from flexarm_tools.sim.sweep import draw_robustness, parse_latency_draw, robustness_by_point
    grid = [parse_param("command=effort,feedback"), parse_param("delay_periods=2")]
    lat = [parse_latency_draw("late_fraction=0:0.3")]
    specs = make_specs("paper-3.2-sine", {}, grid, 4, 1, [], lat)
    # effort: 1 of 4 draws stable; feedback: all 4, but one of its tasks failed
    rows = [{"id": s["id"], "diverged": s["latency"]["command"] == "effort" and s["draw"] > 0,
             "theta_err_max_last_s": 1e-3 if s["latency"]["command"] == "feedback" else np.inf}
            for s in specs]
    rows[7] = {"id": 7, "error": "task lost: KilledWorker"}
    pts = robustness_by_point(rows, specs, grid, [], lat)
    assert [p["point"] for p in pts] == [{"command": "effort", "delay_periods": 2.0},
                                         {"command": "feedback", "delay_periods": 2.0}]
    assert [(p["draws"], p["stable"], p["failed"]) for p in pts] == [(4, 1, 0), (3, 3, 1)]
    assert pts[0]["text"] == ("command=effort: stable in 25 % of 4 draws with late_fraction in "
                              "[0, 0.3]")
    assert pts[1]["text"].startswith("command=feedback: stable in 100 % of 3 draws")
    assert pts[1]["text"].endswith("; 1 task failed")
    # a single grid point: the pooled line says it all
    assert robustness_by_point(rows[:4], specs[:4], [parse_param("command=effort")], [], lat) == []
    summary = dict(robustness(rows, [], lat), points=pts)
    good = [r for r in rows if not r.get("error")]
    assert draw_robustness(good, summary, tmp_path, "t") == ["robustness.png", "robustness.svg"]
    assert (tmp_path / "robustness.png").stat().st_size > 1000


def test_local_cluster_workers_follow_the_cpu_affinity(monkeypatch):
    """One worker per core this process may run on, not per core of the machine."""
    import os

    from flexarm_tools.sim import sweep
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3}, raising=False)
    assert sweep.default_workers() == 1
    monkeypatch.delattr(os, "sched_getaffinity")
    assert sweep.default_workers() == 64


def test_resume_on_a_full_disk_keeps_the_old_file_and_no_tmp(tmp_path, monkeypatch):
    """A file of the earlier layout is rewritten for --resume; when that write fails (here: a
    full disk at fsync) the OSError is raised for the command to name, the file is as it was
    and no sweep.csv.tmp is left behind."""
    import errno
    import os

    from flexarm_tools.sim.sweep import prepare_resume
    f = tmp_path / "sweep.csv"
    text = "id,draw,diverged,error\n0,0,True,run stopped at t = 0 s\n1,0,False,\n"
    f.write_text(text)

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        prepare_resume(f, ["id", "draw", "diverged", "stop_reason", "error"])
    assert f.read_text() == text
    assert not (tmp_path / "sweep.csv.tmp").exists()


def test_sweep_json_is_strict_json_with_null_for_what_is_not_finite():
    """A grid point where every task failed has no stable share, a short run no decay rate, a
    stopped run no finite theta error: null in sweep.json, which strict readers (jq,
    JavaScript) refuse as bare NaN or Infinity."""
    import json

    from flexarm_tools.sim.sweep import strict_json
    s = robustness([{"id": 0, "error": "task lost: KilledWorker"}], [])
    assert s["draws"] == 0 and s["stable_fraction"] is None
    rows = [{"id": 0, "decay_rate_per_s": float("nan"), "theta_err_max_last_s": float("inf"),
             "half_life_s": -float("inf"), "t_end": 3.0, "diverged": True, "stop_reason": ""}]
    text = strict_json({"robustness": dict(s, points=[s]), "rows": rows, "n": (1, np.nan)})

    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")
    out = json.loads(text, parse_constant=refuse)
    assert out["robustness"]["stable_fraction"] is None
    assert out["robustness"]["points"][0]["stable_fraction"] is None
    assert out["rows"] == [{"id": 0, "decay_rate_per_s": None, "theta_err_max_last_s": None,
                            "half_life_s": None, "t_end": 3.0, "diverged": True,
                            "stop_reason": ""}]
    assert out["n"] == [1, None]


def test_the_robustness_histogram_holds_the_finite_positive_errors(tmp_path, monkeypatch):
    """robustness.png (one grid point): the histogram is of log10 of the draws' largest theta
    errors that are finite and > 0; a run with none (inf, NaN, an empty cell, 0) is not in it."""
    import matplotlib.axes

    from flexarm_tools.sim.sweep import draw_robustness
    seen = []
    real_hist = matplotlib.axes.Axes.hist

    def hist(self, x, *a, **kw):
        seen.append(np.asarray(x, float))
        return real_hist(self, x, *a, **kw)
    monkeypatch.setattr(matplotlib.axes.Axes, "hist", hist)
    rows = [{"id": i, "theta_err_max_last_s": v} for i, v in
            enumerate([1e-3, float("inf"), float("nan"), "", 0.0, 0.2, None])]
    summary = robustness(rows, [])
    assert draw_robustness(rows, summary, tmp_path, "t") == ["robustness.png", "robustness.svg"]
    assert len(seen) == 1
    np.testing.assert_allclose(seen[0], [-3, math.log10(0.2)])
    seen.clear()
    draw_robustness(rows[1:5], robustness(rows[1:5], []), tmp_path, "t")
    assert seen == []                      # no finite error: no histogram (the figure is drawn)



def test_local_cluster_keeps_the_users_worker_preloads(monkeypatch):
    """The workers' lifetime preload comes after the user's own (Dask's config
    distributed.worker.preload), not instead of it: an explicit preload= replaces the config."""
    import dask
    import dask.distributed

    from flexarm_tools.sim import sweep
    got = {}
    monkeypatch.setattr(dask.distributed, "LocalCluster", lambda **kw: got.update(kw))
    for users in (["site.my_preload"], "site.my_preload"):
        with dask.config.set({"distributed.worker.preload": users}):
            sweep.local_cluster(1)
        assert got["preload"] == ["site.my_preload", "flexarm_tools.sim.worker_lifetime"]
    sweep.local_cluster(1)
    assert got["preload"] == ["flexarm_tools.sim.worker_lifetime"]
