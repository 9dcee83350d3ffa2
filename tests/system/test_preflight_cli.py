"""The pre-flight stability check on the command line (issue 11 item 5): scripts/simulate and
scripts/run refuse with --strict, exit code 2 and one line naming the rate (and the delay), an
unstable configuration, before any simulated second is spent (scripts/run: before any node
starts, so these cases send no DDS traffic); a stable one runs. The limits are SPEC 7's: the
direct law at 1 kHz has spectral radius 11.7 at rest, stable from ~7.3 kHz; the 1 kHz sampled
law takes one period of command delay, not two (tests/unit/test_preflight.py)."""
import subprocess
import sys

import pytest

from flexarm_tools.recording.runfiles import read_csv

SIMULATE, RUN = "flexarm_tools.sim.cli_simulate", "flexarm_tools.ops.launcher"
SAMPLED_1KHZ = ["--scenario", "paper-3.2-sine", "--rate", "1000", "--discretization", "sampled",
                "--duration", "0.05", "--quiet"]
DIRECT_1KHZ = ["--scenario", "paper-3.1-constant", "--rate", "1000", "--discretization",
               "direct", "--duration", "0.05", "--quiet"]


def cli(module, *args, cwd=None):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def refused(r, prog, *words):
    """Exit code 2, one stderr line, no traceback, the words in it."""
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"{prog}: ERROR: pre-flight:") and "UNSTABLE" in lines[0], lines
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def test_simulate_strict_refuses_two_periods_of_delay_and_runs_one(tmp_path):
    """Plain effort, 1 kHz sampled: --delay-periods 2 is refused (the torques in flight are
    part of the check), --delay-periods 1 runs to its end."""
    r = cli(SIMULATE, *SAMPLED_1KHZ, "--delay-periods", "2", "--strict",
            "--out", str(tmp_path / "d2"))
    refused(r, "simulate", "1000 Hz", "2 period(s) of command delay")
    assert not (tmp_path / "d2" / "run.csv").exists()
    r = cli(SIMULATE, *SAMPLED_1KHZ, "--delay-periods", "1", "--strict",
            "--out", str(tmp_path / "d1"))
    assert r.returncode == 0, r.stderr
    _, data = read_csv(tmp_path / "d1" / "run.csv")
    assert data.shape[0] == 51


def test_simulate_strict_refuses_the_direct_law_at_1kHz_naming_a_stable_rate(tmp_path):
    r = cli(SIMULATE, *DIRECT_1KHZ, "--strict", "--out", str(tmp_path))
    line = refused(r, "simulate", "direct at 1000 Hz", "at the initial state", "stable from")
    rate = float(line.split("stable from ")[1].split(" Hz")[0])
    assert 7300 < rate <= 10000
    assert not (tmp_path / "run.csv").exists()


def test_simulate_strict_judges_predict_without_a_delay(tmp_path):
    """--predict with --delay-periods 0 predicts over nothing: the loop is judged (and refused)
    as the plain law is, never left unjudged by --strict."""
    r = cli(SIMULATE, *DIRECT_1KHZ, "--predict", "--delay-periods", "0", "--strict",
            "--out", str(tmp_path))
    refused(r, "simulate", "direct at 1000 Hz", "stable from")
    assert not (tmp_path / "run.csv").exists()


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_run_strict_refuses_the_direct_law_at_1kHz_before_any_node_starts(tmp_path, mode):
    """scripts/run judges before it takes a ROS domain or starts a node (so this sends nothing);
    in real time the line says what was judged: the plant takes the feedback command the
    controller node publishes, so the driver's loop without the real-time delay."""
    r = cli(RUN, *DIRECT_1KHZ, "--mode", mode, "--strict", "--out", str(tmp_path / "r"),
            cwd=tmp_path)
    line = refused(r, "run", "direct at 1000 Hz", "stable from")
    assert ("feedback command" in line and "real-time delay" in line) == (mode == "realtime")
    assert not any((tmp_path / "r").iterdir())        # no params.yaml, no node log


def test_simulate_names_a_delay_it_cannot_judge_and_runs(tmp_path):
    """--delay-periods 2000: 2000 answers in flight, beyond the 64 the map models (its cost
    grows with them: this took hours before the run started). One WARNING line, also with
    --quiet and --strict (which refuses a run judged unstable; this one is not judged), and the
    run goes on to its end."""
    r = cli(SIMULATE, *SAMPLED_1KHZ, "--delay-periods", "2000", "--strict",
            "--out", str(tmp_path))
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("simulate: WARNING: pre-flight: not judged: 2000 ticks"), lines
    assert "beyond the 64" in lines[0] and "--strict" in lines[0]
    _, data = read_csv(tmp_path / "run.csv")
    assert data.shape[0] == 51
