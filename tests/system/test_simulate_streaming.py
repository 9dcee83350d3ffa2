"""scripts/simulate streams run.csv to disk: the same bytes as writing the whole log at once,
a bounded summary for long runs, and a one-line refusal (exit 2) naming what an absurd run
would need."""
import json
import subprocess
import sys

import numpy as np
import pytest

from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_tools.recording.runfiles import read_csv, write_csv
from flexarm_tools.sim import streaming
from flexarm_tools.sim.simulation import simulate


def simulate_cli(*args):
    return subprocess.run([sys.executable, "-m", "flexarm_tools.sim.cli_simulate", *args],
                          capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("extra", [[], ["--no-mcap"]])
def test_streamed_csv_is_the_whole_log_written_at_once(tmp_path, extra):
    args = ["--scenario", "paper-3.2-sine", "--duration", "1.5", "--rate", "1000",
            "--discretization", "sampled", "--log-rate", "500"]
    r = simulate_cli(*args, *extra, "--quiet", "--out", str(tmp_path / "run"))
    assert r.returncode == 0, r.stderr
    scen = load_scenario("paper-3.2-sine").with_overrides(duration=1.5, rate_hz=1000,
                                                           discretization="sampled")
    write_csv(tmp_path / "ref.csv", simulate(scen, log_every=2).log)
    assert (tmp_path / "run" / "run.csv").read_bytes() == (tmp_path / "ref.csv").read_bytes()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert "summary_rows_every" not in summary and summary["samples"] == 751


def test_long_run_summary_from_every_mth_row(tmp_path, monkeypatch):
    """Past SUMMARY_ROWS the summary reads every m-th CSV row (and says so)."""
    monkeypatch.setattr(streaming, "SUMMARY_ROWS", 100)
    scen = load_scenario("paper-3.2-sine").with_overrides(duration=1.0, rate_hz=1000,
                                                           discretization="sampled")
    run = streaming.StreamedRun(tmp_path, scen, 1, keep_all=False)
    res = simulate(scen, sink=run)
    summary = run.finish(res.error)
    assert summary["summary_rows_every"] == 11 and summary["samples"] == 91   # ceil(1001 / 100)
    _, rows = read_csv(tmp_path / "run.csv")
    assert len(rows) == 1001


@pytest.mark.parametrize("args,needs", [
    (["--duration", "1e7"], "GB on disk"),                  # 1e11 samples at 10 kHz: 90 TB
    (["--rate", "1e6", "--duration", "1e5"], "GB on disk"),  # 1e11 samples: 50 TB
    (["--duration", "9e9"], "integer-ns clock"),
])
def test_absurd_runs_refused_in_one_line(tmp_path, args, needs):
    r = simulate_cli("--scenario", "paper-3.2-sine", *args, "--quiet",
                     "--out", str(tmp_path / "x"))
    assert r.returncode == 2, r.stderr
    assert needs in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "x" / "run.csv").exists()


def test_mcap_is_streamed_too_not_refused_for_the_memory_of_its_rows(tmp_path, monkeypatch):
    """run.mcap no longer keeps every sample's row: a run whose rows would not fit in memory
    (1 MB available, 2.16 MB of rows) is not refused and writes run.csv and a complete
    run.mcap, every sample's six messages."""
    from flexarm_tools.recording import reader
    from flexarm_tools.sim import simulation
    monkeypatch.setattr(simulation, "memory_available", lambda: 1 << 20)
    scen = load_scenario("paper-3.2-sine").with_overrides(duration=1.0)
    run = streaming.StreamedRun(tmp_path, scen, 1, keep_all=True)
    res = simulate(scen, sink=run)
    run.finish(res.error)
    assert reader.order_problems(tmp_path / "run.mcap") == []
    counts = reader.topic_counts(tmp_path / "run.mcap")
    assert counts["/joint_states"] == counts["/clock"] == 10_001
    assert len(read_csv(tmp_path / "run.csv")[1]) == 10_001
