"""First use on a fresh checkout: bad input is refused BEFORE the setup's pip and colcon
(scripts/first_use.sh, flexarm_tools/precheck.py).

The shared venv is never touched: the repository's files (tracked and new, as in the working
tree) are copied into tmp_path, which has no .venv and no ros_ws/install, and the user's
commands run there. Only `scripts/setup --check-env` may run (a venv, and PyYAML in it if no
interpreter here has it); that the rest of the setup did not run is read from what it would have left:
no requirements or colcon stamp, no ROS wheel in the venv, no ros_ws/build or install.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

BAD_SCENARIO = """\
scenario:
  name: first-use
  duration: {value: 0.01, unit: s}
  controler: {law: "3.1", discretization: sampled, rate: {value: 1000, unit: Hz}}
"""


def fresh_copy(dest: Path) -> Path:
    """The working tree's files without anything the setup made (as a fresh clone)."""
    names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                           cwd=REPO, capture_output=True, check=True).stdout.split(b"\0")
    for name in filter(None, (n.decode() for n in names)):
        src = REPO / name
        if not src.exists() and not src.is_symlink():     # deleted in the working tree
            continue
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            os.symlink(os.readlink(src), dest / name)
        else:
            shutil.copy2(src, dest / name)
    return dest


def setup_did_not_run(root: Path) -> None:
    venv = root / ".venv"
    assert not (venv / ".flexarm-requirements.sha256").exists()
    assert not (venv / ".flexarm-colcon.sha256").exists()
    site = list(venv.glob("lib/python3*/site-packages"))
    assert site                  # the venv exists; the check installs PyYAML at most, no numpy
    for wheel in ("numpy", "rclpy", "numba"):
        assert not (site[0] / wheel).exists(), wheel
    assert not (root / "ros_ws" / "install").exists()
    assert not (root / "ros_ws" / "build").exists()


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    root = fresh_copy(tmp_path_factory.mktemp("fresh") / "flexarm")
    assert not (root / ".venv").exists() and not (root / "ros_ws" / "install").exists()
    return root


def run(root: Path, cmd: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items()
           if k not in ("VIRTUAL_ENV", "PYTHONPATH", "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH",
                        "NUMBA_CACHE_DIR", "FLEXARM_SETUP_QUIET")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if not p.startswith(str(REPO)))
    return subprocess.run([str(root / "scripts" / cmd), *args], cwd=root, env=env,
                          capture_output=True, text=True, timeout=timeout)


def one_line(r: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_bad_scenario_file_before_the_setup(fresh, tmp_path):
    scen = tmp_path / "s.yaml"
    scen.write_text(BAD_SCENARIO)
    r = run(fresh, "simulate", "--scenario", str(scen), "--out", str(tmp_path / "out"))
    assert r.returncode == 2, r.stderr
    line = one_line(r)
    for word in ("s.yaml:4", "scenario.controler", "unknown key", "did you mean `controller`?"):
        assert word in line, (word, line)
    setup_did_not_run(fresh)


def test_bad_scenario_while_another_setup_runs(fresh, tmp_path):
    """scripts/demo (or scripts/test) setting up in the same checkout holds the setup's lock for
    minutes; a bad scenario given meanwhile is still refused at once, not after that wait."""
    import fcntl
    import hashlib
    scen = tmp_path / "s.yaml"
    scen.write_text(BAD_SCENARIO)
    tag = hashlib.sha256(str(fresh).encode()).hexdigest()[:16]
    lock = Path(os.environ.get("TMPDIR", "/tmp")) / f"flexarm-setup-{tag}.lock"
    # the lock held below is the setup's own: a first-use check creates this very file (were
    # the name setup gives it another, the test would hold a lock nobody takes)
    lock.unlink(missing_ok=True)
    r = run(fresh, "simulate", "--scenario", str(scen), "--out", str(tmp_path / "out"),
            timeout=60)
    assert r.returncode == 2 and lock.exists(), (r.returncode, r.stderr)
    with open(lock, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)          # as the other setup's `flock 9`
        r = run(fresh, "simulate", "--scenario", str(scen), "--out", str(tmp_path / "out"),
                timeout=60)
    assert r.returncode == 2, r.stderr
    assert "did you mean `controller`?" in one_line(r)


@pytest.mark.parametrize("cmd, args, words", [
    ("run", ["--scenario", "paper-3.2-sine", "--timeout", "-1", "--out", "{tmp}/r"],
     ["--timeout", "-1"]),
    ("run", ["--scenario", "paper-3.2-sine", "--mode", "realtime", "--rate", "1000",
             "--controller-rate", "300", "--out", "{tmp}/r"],
     ["--controller-rate 300", "whole number of --rate periods"]),
    ("demo", ["--duration", "nan"], ["--duration", "nan"]),
    ("sweep", ["--scenario", "{tmp}/s.yaml", "--param", "eps=1e-6", "--out", "{tmp}/s"],
     ["s.yaml:4", "scenario.controler"]),
    ("simulate", ["--scenario", "{tmp}/nope.yaml", "--out", "{tmp}/o"], ["nope.yaml", "not found"]),
    ("soak", ["--scenario", "{tmp}/s.yaml", "--duration", "5"], ["s.yaml:4", "scenario.controler"]),
    ("ros2run", ["flexarm_controller", "controller_node", "--ros-args", "--params-file",
                 "{tmp}/s.yaml"], ["-p scenario:=", "s.yaml:4", "scenario.controler"]),
    ("bench", ["--only", "offline", "--json", "/proc/flexarm-first-use.json"],
     ["--json", "/proc/flexarm-first-use.json", "cannot write"]),
])
def test_bad_input_of_each_command_before_the_setup(fresh, tmp_path, cmd, args, words):
    (tmp_path / "s.yaml").write_text(BAD_SCENARIO)
    r = run(fresh, cmd, *[a.format(tmp=tmp_path) for a in args])
    assert r.returncode == 2, r.stderr
    line = one_line(r)
    for word in words:
        assert word in line, (word, line)
    setup_did_not_run(fresh)


def test_help_before_the_setup(fresh):
    r = run(fresh, "simulate", "--help")
    assert r.returncode == 0, r.stderr
    assert "usage: scripts/simulate" in r.stdout and "--scenario" in r.stdout
    setup_did_not_run(fresh)
