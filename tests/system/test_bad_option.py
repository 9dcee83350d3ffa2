"""An option value argparse itself refuses, to every user-facing command: one line on stderr
naming the option and the value, exit code 2 (flexarm_tools/cli_args.py). Plain argparse
printed its whole usage block first (`scripts/run --timeout abc`: a dozen lines); so did the
commands' own `parser.error` checks after parsing (check_driver --duration 0).

Each case runs as a user runs it (the script in scripts/, the module for the `python -m` tools)
and through the first-use check (flexarm_tools/precheck.py, what the scripts run before the
setup on a fresh clone: it holds what the command printed back and prints it once). The
option values are refused by the parser, before any node, domain or file is touched.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# (id, script in scripts/ or None, module, arguments, the words the one line must contain)
CASES = [
    ("simulate", "simulate", "flexarm_tools.sim.cli_simulate",
     ["--scenario", "paper-3.2-sine", "--rate", "abc", "--out", "{tmp}/o"], ["--rate", "'abc'"]),
    ("sweep", "sweep", "flexarm_tools.sim.sweep",
     ["--scenario", "paper-3.2-sine", "--draws", "x", "--out", "{tmp}/o"], ["--draws", "'x'"]),
    ("run", "run", "flexarm_tools.ops.launcher",
     ["--scenario", "paper-3.2-sine", "--timeout", "abc", "--out", "{tmp}/o"],
     ["--timeout", "'abc'"]),
    ("run-mode", "run", "flexarm_tools.ops.launcher",
     ["--scenario", "paper-3.2-sine", "--mode", "fast", "--out", "{tmp}/o"],
     ["--mode", "'fast'"]),
    ("bench", "bench", "flexarm_tools.ops.bench",
     ["--json", "{tmp}/b.json", "--soak-duration", "abc"], ["--soak-duration", "'abc'"]),
    ("check_driver", "check_driver", "flexarm_tools.ops.check_driver",
     ["--duration", "abc"], ["--duration", "'abc'"]),
    ("check_driver-zero", "check_driver", "flexarm_tools.ops.check_driver",
     ["--duration", "0"], ["--duration", "got 0"]),
    ("soak", "soak", "flexarm_tools.ops.soak", ["--duration", "abc"], ["--duration", "'abc'"]),
    ("soak-zero", "soak", "flexarm_tools.ops.soak", ["--duration", "0"], ["--duration", "got 0"]),
    ("soak-rate-nan", "soak", "flexarm_tools.ops.soak", ["--rate", "nan"], ["--rate", "got nan"]),
    ("replay", "replay", "flexarm_tools.recording.replay",
     ["{tmp}/run.mcap", "--start", "abc"], ["--start", "'abc'"]),
    ("plot", "plot", "flexarm_tools.recording.plot",
     ["{tmp}/run", "--scale", "abc"], ["--scale", "'abc'"]),
    ("plot-fps", "plot", "flexarm_tools.recording.plot",
     ["{tmp}/run", "--fps", "0"], ["--fps", "got 0"]),
    ("stability", None, "flexarm_tools.sim.stability", ["--duration", "abc"],
     ["--duration", "'abc'"]),
    ("bench_ros", None, "flexarm_tools.ops.bench_ros", ["--timeout", "abc"],
     ["--timeout", "'abc'"]),
    ("mcap_io", None, "flexarm_tools.recording.mcap_io", ["recovr", "a.mcap", "b.mcap"],
     ["'recovr'"]),
]


def one_line(r, words):
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr            # no usage block before it, nothing twice
    assert "usage:" not in r.stderr, r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def argv(args, tmp):
    return [a.format(tmp=tmp) for a in args]


@pytest.mark.parametrize("case, script, module, args, words", CASES, ids=[c[0] for c in CASES])
def test_a_bad_option_value_is_one_line_exit_2(case, script, module, args, words, tmp_path):
    cmd = ([str(REPO / "scripts" / script)] if script
           else [sys.executable, "-m", module])
    r = subprocess.run(cmd + argv(args, tmp_path), capture_output=True, text=True,
                       timeout=300, cwd=tmp_path, env={**os.environ, "FLEXARM_SETUP_QUIET": "1"})
    one_line(r, words)
    assert not (tmp_path / "o").exists() and not (tmp_path / "b.json").exists()


@pytest.mark.parametrize("case, script, module, args, words",
                         [c for c in CASES if c[1]], ids=[c[0] for c in CASES if c[1]])
def test_the_first_use_check_prints_the_line_once(case, script, module, args, words, tmp_path):
    """What the scripts run before the setup on a fresh clone: the same one line, exit 2."""
    r = subprocess.run([sys.executable, "-m", "flexarm_tools.precheck", module,
                        *argv(args, tmp_path)], capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    one_line(r, words)


def test_the_recorders_command_line_too():
    """The recorder node's options (recorder_node runs it after the ROS arguments are gone)."""
    from flexarm_tools.recording.recorder import parse_args
    r = subprocess.run([sys.executable, "-c", "import sys; from flexarm_tools.recording."
                        "recorder import parse_args; parse_args(sys.argv[1:])",
                        "--chunk-interval", "abc"], capture_output=True, text=True, timeout=60)
    one_line(r, ["--chunk-interval", "'abc'"])
    assert parse_args(["--chunk-interval", "0.5"]).chunk_interval == 0.5
