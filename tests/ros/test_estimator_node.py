"""Through the nodes on estimates (issue 9): scripts/run --sensors starts the plant in sensor
mode (readings on flexarm/sensors/*), the estimator node and the controller remapped to its
states. In lock-step the estimator waits for every scheduled reading, so the run is the offline
run on estimates (`observed_loop.simulate_observed` with the same sensor file and seed); run.csv
keeps the true state in its usual columns and adds the estimate columns of the offline run.csv
(`ESTIMATE_COLUMNS`, from the estimator's topics paired by stamp)."""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_tools.recording.reader import FRESH_COLUMN
from flexarm_tools.recording.runfiles import read_csv, write_csv
from flexarm_tools.sim.observed_loop import ESTIMATE_COLUMNS, simulate_observed
from flexarm_tools.sim.observer import make_observer
from flexarm_tools.sim.simulation import CSV_COLUMNS

from conftest import RT_RATE, rt_samples

pytestmark = pytest.mark.timeout(1800)
NC = len(CSV_COLUMNS)


def _run(repo_root, out, domain, *args, rate=1000.0):
    return subprocess.run(["bash", str(repo_root / "scripts" / "run"), "--scenario",
                           "paper-3.2-sine", "--rate", repr(rate), "--discretization", "sampled",
                           "--sensors", "realistic", "--out", str(out), "--domain-id",
                           str(domain), *args], capture_output=True, text=True, timeout=1500)


def test_lockstep_on_estimates_equals_offline(repo_root, tmp_path, ros_domain_id):
    out = tmp_path / "ros"
    # run.csv from the in-process logger, and from run.mcap too (run_info compares the two)
    r = _run(repo_root, out, ros_domain_id, "--mode", "lockstep", "--duration", "0.5",
             "--csv-from", "logger")
    assert r.returncode == 0, f"scripts/run failed ({r.returncode}):\n{r.stderr}"
    header, ros = read_csv(out / "run.csv")
    assert header[:len(CSV_COLUMNS)] == list(CSV_COLUMNS)
    scen = load_scenario("paper-3.2-sine").with_overrides(duration=0.5, rate_hz=1000.0,
                                                          discretization="sampled")
    ref = simulate_observed(scen, make_observer("realistic", scen))
    off = ref.log[:, :len(CSV_COLUMNS)]
    assert ros.shape[0] == off.shape[0]
    diff = np.abs(ros[:, :len(CSV_COLUMNS)] - off).max(axis=0)
    worst = {c: d for c, d in zip(CSV_COLUMNS, diff) if d > 1e-9}
    assert not worst, f"columns differing by more than 1e-9: {worst}"
    info = json.loads((out / "run_info.json").read_text())
    assert set(info["exit_codes"].values()) == {0}, info["exit_codes"]

    # the estimate columns: those of the offline run.csv (as scripts/simulate --sensors writes
    # it), same names and order, after the usual ones
    write_csv(tmp_path / "offline.csv", ref.log, ESTIMATE_COLUMNS)
    off_header, off_csv = read_csv(tmp_path / "offline.csv")
    assert header == off_header == list(CSV_COLUMNS) + list(ESTIMATE_COLUMNS)
    est, off_est = ros[:, NC:], off_csv[:, NC:]
    assert np.isfinite(est).all(), "a lock-step sample without its estimate"
    if np.array_equal(ros[:, :NC], off_csv[:, :NC]):   # the run is the offline one bit for bit
        bad = [c for c, a, b in zip(ESTIMATE_COLUMNS, est.T, off_est.T)
               if not np.array_equal(a, b)]
        assert not bad, f"estimate columns not bit-identical to the offline run.csv: {bad}"
    else:
        np.testing.assert_allclose(est, off_est, rtol=1e-9, atol=1e-12)
    # estimates, not copies of the true state (which the usual columns hold: the offline
    # plant's, compared above)
    c = {n: i for i, n in enumerate(header)}
    for n in ("theta1", "delta11", "ddelta11"):
        assert np.any(ros[:, c[f"{n}_hat"]] != ros[:, c[n]])
    # each estimate is paired with its own sample: the error is below the sensors' resolution
    # scale (encoder quantum 4.8e-5 rad, PSD noise 10 um), far below one sample's motion
    half = ros[:, 0] >= 0.25
    e = ros[half, c["theta1_hat"]] - ros[half, c["theta1"]]
    assert np.sqrt(np.mean(e ** 2)) < 1e-4
    s = json.loads((out / "summary.json").read_text())
    assert s["estimator"]["sensors"] == "realistic"
    assert s["estimator"]["rows_with_estimate"] == len(ros)
    assert info["rows"]["estimates"]["rows_without_estimate"] == 0
    # the recording has the estimator's topics and gives the same rows, estimates included
    assert info["mcap"]["rows"]["estimates"]["rows_without_estimate"] == 0
    assert info["mcap"]["same_rows_as_logger"] is True


def test_realtime_on_estimates_has_the_estimate_columns(repo_root, tmp_path, ros_domain_id):
    """A short real-time run with --sensors: the estimate columns after the usual ones,
    command_fresh last; a row has its sample's whole estimate or NaN in all of them (never a
    neighbour's, never a partial one), and the report counts the rows without one."""
    out = tmp_path / "rt"
    # 4 s: a stall of the machine of 0.15 s (seen beside other runs: the answers of 37 samples
    # came back 150 ms late and were refused as stale) is 4 % of the run, not 8 % of 2 s
    r = _run(repo_root, out, ros_domain_id, "--mode", "realtime", "--duration", "4",
             rate=RT_RATE)
    info = json.loads((out / "run_info.json").read_text())
    # a run whose estimator stopped, or whose plant stopped (the plain-effort loop on
    # estimates runs away on a loaded machine: docs/estimator.md), is reported as failed (exit
    # code 1) with the process named, run.csv still written; the expected failure below
    assert r.returncode == 0 or any(w in info["error"] for w in ("estimator exited",
                                                                 "plant exited")), \
        f"scripts/run failed ({r.returncode}):\n{r.stderr}"
    header, data = read_csv(out / "run.csv")
    assert header == list(CSV_COLUMNS) + list(ESTIMATE_COLUMNS) + [FRESH_COLUMN]
    est = data[:, NC:NC + len(ESTIMATE_COLUMNS)]
    have = np.isfinite(est).all(axis=1)
    assert have.any()
    assert not (np.isfinite(est).any(axis=1) & ~have).any(), "a row with part of an estimate"
    rep = info["rows"]["estimates"]
    assert rep["rows_without_estimate"] == int((~have).sum())
    assert have.sum() <= rep["messages"]["estimate_joint_states"]
    s = json.loads((out / "summary.json").read_text())
    assert s["estimator"]["rows_with_estimate"] == int(have.sum())
    # the estimates of the first samples (before any state sample was lost) track the arm
    c = {n: i for i, n in enumerate(header)}
    first = np.flatnonzero(have)[:5]
    assert np.abs(data[first, c["theta1_hat"]] - data[first, c["theta1"]]).max() < 1e-2
    # the arm obeyed the controller for most of the run (a latched overspeed stop of the
    # controller leaves run.csv and the exit codes as they are: the plant counts what it took).
    # Until the driver had its own estimate (flexarm_plant/driver_estimate.py) this was the
    # recorded expected failure: the plant in sensor mode took the plain effort only, and at
    # 250 Hz with one period of delay that loop runs away, on estimates and on the true state
    # alike (tests/unit/test_driver_estimate.py); the controller stopped for overspeed after
    # 169 answers (0.7 s) while every row had its estimate. Now the driver evaluates the
    # feedback command on its own estimate, as without sensors on its state. (The controller
    # sends both kinds for each sample and the plant takes both: the samples answered are the
    # larger count, not the sum.)
    st = info["plant_stats"]
    obeyed = max(st["accepted_effort"], st["accepted_feedback"]) / max(st["periods"], 1)
    assert r.returncode == 0, f"scripts/run failed ({r.returncode}): {info['error']}"
    assert have.mean() > 0.9, f"{int(have.sum())} of {len(data)} rows have an estimate"
    # what a failure needs to be explained: a late start (rows before the first fresh
    # command), or answers that came too late during the run (a stall of the machine)
    fresh = data[:, header.index(FRESH_COLUMN)] == 1
    late = int(np.argmax(fresh)) if fresh.any() else len(data)
    assert obeyed >= 0.9, (f"the plant took commands on {obeyed:.0%} of its periods ({late} "
                           f"rows before the first fresh command, {int((~fresh).sum())} rows "
                           f"without one; missed_periods {st.get('missed_periods')}, "
                           f"{st.get('rejected_stale')} answers refused as stale)")
    assert st["accepted_feedback"] > 0 and st["driver_estimate"]["counters"]["accepted"] > 0
    assert len(data) > rt_samples(1.0)
