"""Bad input to the user's commands (issue 12 item 8): one line naming the option or file and the
value, exit code 2, no traceback. One subprocess per case; each case was found failing (a
traceback, exit 1, or a line naming neither option nor value) by a hostile run of the commands.
scripts/simulate's own cases (files, units, --out) are in test_bad_input.py.
"""
import subprocess
import sys

import pytest

MODULES = {"simulate": "flexarm_tools.sim.cli_simulate", "sweep": "flexarm_tools.sim.sweep",
           "plot": "flexarm_tools.recording.plot", "replay": "flexarm_tools.recording.replay",
           "run": "flexarm_tools.ops.launcher", "bench": "flexarm_tools.ops.bench",
           "soak": "flexarm_tools.ops.soak"}

SIM = ["--scenario", "paper-3.2-sine", "--duration", "0.01", "--rate", "1000",
       "--discretization", "sampled", "--quiet"]
SWEEP = ["--scenario", "paper-3.2-constant", "--param", "eps=1e-6", "--duration", "0.1",
         "--no-progress"]

# (id, command, arguments ({tmp}: the test's directory, {run}: a small finished run), the
# words the one stderr line must contain)
CASES = [
    ("run-out-is-file", "run", SIM + ["--out", "{tmp}/afile"],
     ["--out", "afile", "not a directory"]),
    ("run-timeout-negative", "run", SIM + ["--timeout", "-1", "--out", "{tmp}/r"],
     ["--timeout", "-1"]),
    # the soak's check of --controller-rate (shared), against the run's driver rate, and
    # lock-step, where the plant waits for an answer to every state: before any node starts
    ("run-controller-rate-not-a-divisor", "run",
     SIM + ["--mode", "realtime", "--controller-rate", "300", "--out", "{tmp}/r"],
     ["--controller-rate 300", "whole number of --rate periods"]),
    ("run-controller-rate-above-rate", "run",
     SIM + ["--mode", "realtime", "--rate", "250", "--controller-rate", "500", "--out",
            "{tmp}/r"],
     ["--controller-rate 500", "at most --rate 250"]),
    ("run-controller-rate-nan", "run",
     SIM + ["--mode", "realtime", "--controller-rate", "nan", "--out", "{tmp}/r"],
     ["--controller-rate nan", "whole number of --rate periods"]),
    ("run-controller-rate-lockstep", "run",
     SIM + ["--controller-rate", "500", "--out", "{tmp}/r"],
     ["--controller-rate 500", "only in real time"]),
    ("sweep-resume-foreign-dir", "sweep",
     SWEEP + ["--resume", "--out", "{tmp}/foreign"],
     ["--resume", "foreign", "sweep_spec.json"]),
    ("sweep-resume-garbled-spec", "sweep",
     SWEEP + ["--resume", "--out", "{tmp}/garbled"],
     ["--resume", "sweep_spec.json", "not a sweep spec"]),
    ("sweep-workers-zero", "sweep",
     SWEEP + ["--workers", "0", "--out", "{tmp}/s"],
     ["--workers", "0"]),
    ("sweep-resume-binary-results", "sweep",
     SWEEP + ["--resume", "--out", "{tmp}/garbled-results"],
     ["--resume", "sweep.csv", "not a sweep's results"]),
    ("sweep-curves-negative", "sweep",
     SWEEP + ["--curves", "-1", "--out", "{tmp}/s"],
     ["--curves", "-1"]),
    # the draws of a delay are whole periods: 0.5:0.7 has none (was numpy's traceback)
    ("sweep-latency-delay-not-whole", "sweep",
     SWEEP + ["--draws", "2", "--latency", "delay_periods=0.5:0.7", "--out", "{tmp}/s"],
     ["--latency delay_periods", "0.5:0.7", "whole numbers"]),
    # nothing listens on loopback port 1: refused at once, not after Dask's 30-70 s of retries
    ("sweep-scheduler-nothing-listening", "sweep",
     SWEEP + ["--scheduler", "tcp://127.0.0.1:1", "--out", "{tmp}/s"],
     ["--scheduler", "tcp://127.0.0.1:1", "refused"]),
    ("plot-out-is-file", "plot", ["{run}/run.csv", "--out", "{tmp}/afile"],
     ["--out", "afile", "not a directory"]),
    ("plot-truncated-csv", "plot", ["{tmp}/cut/run.csv", "--out", "{tmp}/p"],
     ["cut/run.csv", "not a complete run.csv"]),
    ("replay-start-1e300", "replay", ["{run}/run.mcap", "--start", "1e300"],
     ["--start", "1e+300", "past the end"]),
    ("replay-start-nan", "replay", ["{run}/run.mcap", "--start", "nan"], ["--start", "nan"]),
    ("replay-unknown-topic", "replay", ["{run}/run.mcap", "--topics", "/no_such_topic"],
     ["--topics", "/no_such_topic"]),
    ("replay-controller-out-is-file", "replay",
     ["--controller", "{run}/run.mcap", "--out", "{tmp}/afile"],
     ["--out", "afile", "not a directory"]),
    ("bench-json-is-dir", "bench", ["--only", "offline", "--quick", "--json", "{tmp}/foreign"],
     ["--json", "foreign", "is a directory"]),
    ("bench-json-unwritable", "bench",
     ["--only", "offline", "--quick", "--json", "/proc/flexarm-test.json"],
     ["--json", "/proc/flexarm-test.json", "cannot write"]),
    ("bench-soak-duration-zero", "bench", ["--only", "soak", "--soak-duration", "0",
                                           "--json", "{tmp}/b.json"],
     ["--soak-duration", "0", "must be > 0"]),
    ("bench-soak-duration-nan", "bench", ["--only", "soak", "--soak-duration", "nan",
                                          "--json", "{tmp}/b.json"],
     ["--soak-duration", "nan", "must be > 0"]),
    # refused before any of the three nodes starts (each would refuse it on its own)
    ("soak-scenario-missing", "soak", ["--scenario", "{tmp}/nope.yaml", "--duration", "5"],
     ["nope.yaml", "not found"]),
    ("soak-rate-not-whole-ns", "soak", ["--rate", "3000", "--duration", "5"],
     ["--rate", "3000", "whole number of nanoseconds"]),
    ("soak-controller-rate-not-a-divisor", "soak",
     ["--controller-rate", "300", "--duration", "5"],
     ["--controller-rate 300", "whole number of --rate periods"]),
    ("soak-controller-rate-above-rate", "soak",
     ["--rate", "250", "--controller-rate", "500", "--duration", "5"],
     ["--controller-rate 500", "at most --rate 250"]),
    # the sensor file, refused before any node starts (as scripts/run --sensors)
    ("soak-sensors-missing", "soak", ["--sensors", "{tmp}/nope.yaml", "--duration", "5"],
     ["nope.yaml", "not found"]),
]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    r = subprocess.run([sys.executable, "-m", MODULES["simulate"], *SIM, "--duration", "0.05",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.parametrize("case, cmd, args, words", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2(case, cmd, args, words, small_run, tmp_path):
    (tmp_path / "afile").write_text("not a directory\n")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("someone else's\n")
    (tmp_path / "garbled").mkdir()
    (tmp_path / "garbled" / "sweep_spec.json").write_bytes(b"\x00\xffnot json")
    (tmp_path / "garbled-results").mkdir()
    (tmp_path / "garbled-results" / "sweep.csv").write_bytes(bytes(range(128, 256)))
    (tmp_path / "cut").mkdir()
    text = (small_run / "run.csv").read_text()
    (tmp_path / "cut" / "run.csv").write_text(text[:len(text) // 2])   # cut mid-row
    (tmp_path / "cut" / "scenario.yaml").write_text((small_run / "scenario.yaml").read_text())
    argv = [a.format(tmp=tmp_path, run=small_run) for a in args]
    r = subprocess.run([sys.executable, "-m", MODULES[cmd], *argv], capture_output=True,
                       text=True, timeout=300, cwd=tmp_path)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "pre-flight" not in ln
             and not ln.startswith("sweep: 1 tasks")]     # the sweep's plan line
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not (tmp_path / "foreign" / "sweep.csv").exists()   # the foreign dir untouched
