"""Bad input, one table: every parameter file or option that must be refused is run through
`scripts/simulate` (a subprocess, as a user runs it) and must give exit code 2, exactly one line on
stderr naming the file / key and the value, and no traceback. The cases that are files are also
run through both nodes (`-p scenario:=FILE`): they read the same files.

A case: (id, edit, args, words). ``edit(files)`` changes the texts of a valid scenario
(``s.yaml``), its robot (``robot.yaml``) and gains (``gains.yaml``) files, or adds files
(a table ``traj.csv``); ``args`` are the options after ``--scenario s.yaml``; every word of
``words`` must be in the line ("{tmp}" is the test's directory).
"""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from flexarm_msgs_cfg.params import CONFIG_DIR

REPO = Path(__file__).resolve().parents[2]
SIMULATE = REPO / "scripts" / "simulate"

SCENARIO = """\
scenario:
  name: bad-input
  duration: {value: 0.01, unit: s}
  robot: robot.yaml
  gains: gains.yaml
  plant: {structural_damping_factor: 0.1}
  controller: {law: "3.1", discretization: sampled, rate: {value: 1000, unit: Hz}}
  trajectory:
    kind: constant
    theta_d: {value: [-45.0, 0.0], unit: deg}
  initial_state:
    theta: {value: [-90.0, 0.0], unit: deg}
"""
SINE = """\
  trajectory:
    kind: sine
    offset: {value: [-90.0, 0.0], unit: deg}
    amplitude: {value: [10.0, 10.0], unit: deg}
    omega: {value: [1.0, 1.0], unit: rad/s}
"""
CONSTANT = """\
  trajectory:
    kind: constant
    theta_d: {value: [-45.0, 0.0], unit: deg}
"""
TABLE = """\
  trajectory: {kind: table, file: traj.csv, unit: deg}
"""
CSV_OK = "0, -90, 0, 0, 0\n1, -80, 5, 10, 5\n2, -70, 10, 10, 5\n"


def sub(name, old, new):
    """An edit replacing ``old`` by ``new`` in file ``name`` (``old`` must be there)."""
    def edit(files):
        assert old in files[name], (name, old)
        files[name] = files[name].replace(old, new, 1)
    return edit


def put(name, content):
    def edit(files):
        files[name] = content
    return edit


def both(*edits):
    def edit(files):
        for e in edits:
            e(files)
    return edit


def table(csv, spec=TABLE):
    return both(sub("s.yaml", CONSTANT, spec), put("traj.csv", csv))


S, R, G = "s.yaml", "robot.yaml", "gains.yaml"
CASES = [
    # ---- unknown keys: refused with the closest known name
    ("unknown-section", sub(S, "  controller:", "  controler:"), [],
     ["s.yaml:7", "scenario.controler", "unknown key", "did you mean `controller`?"]),
    ("unknown-initial-state", sub(S, "  initial_state:", "  intial_state:"), [],
     ["scenario.intial_state", "did you mean `initial_state`?"]),
    ("unknown-gain", sub(S, "rate: {value: 1000, unit: Hz}}", "rate: {value: 1000, unit: Hz}, "
                         "Kp: [1, 1, 1, 1, 1, 1]}"), [],
     ["scenario.controller.Kp", "did you mean `K_p`?"]),
    ("unknown-gains-file-key", sub(G, "  beta:", "  betta:"), [],
     ["gains.yaml", "controller.betta", "did you mean `beta`?"]),
    ("unknown-robot-key", sub(R, "      Mh:   {value: 1.0,", "      Mhub: {value: 1.0,"), [],
     ["robot.yaml", "robot.links.link1.Mhub", "did you mean `Mh`?"]),
    ("unknown-trajectory-key", sub(S, "    theta_d:", "    theta_desired:"), [],
     ["scenario.trajectory.theta_desired", "did you mean `theta_d`?"]),
    ("unknown-value-key", sub(S, "duration: {value: 0.01, unit: s}",
                              "duration: {value: 0.01, units: s}"), [],
     ["scenario.duration.units", "did you mean `unit`?"]),
    # ---- law written as a YAML number that is not one of the laws
    ("law-3.10", sub(S, 'law: "3.1"', "law: 3.10"), [], ["scenario.controller.law", "'3.10'"]),
    ("law-unknown", sub(S, 'law: "3.1"', 'law: "3.3"'), [], ["scenario.controller.law", "'3.3'"]),
    ("kind-unknown", sub(S, "kind: constant", "kind: ramp"), [],
     ["scenario.trajectory.kind", "'ramp'"]),
    # ---- angles without a unit
    ("bare-theta", sub(S, "theta: {value: [-90.0, 0.0], unit: deg}", "theta: [-90, 0]"), [],
     ["scenario.initial_state.theta", "[-90, 0]", "angle without a unit"]),
    ("bare-offset", both(sub(S, CONSTANT, SINE),
                         sub(S, "offset: {value: [-90.0, 0.0], unit: deg}", "offset: [-90, 0]")),
     [], ["scenario.trajectory.offset", "[-90, 0]", "angle without a unit"]),
    ("bare-theta_d", sub(S, "theta_d: {value: [-45.0, 0.0], unit: deg}", "theta_d: -0.785"), [],
     ["scenario.trajectory.theta_d", "-0.785", "angle without a unit"]),
    ("table-without-unit", table(CSV_OK, "  trajectory: {kind: table, file: traj.csv}\n"), [],
     ["scenario.trajectory.unit", "missing"]),
    # ---- units: of the wrong dimension or unknown
    ("unit-unknown", sub(S, "unit: deg}\n  initial", "unit: grad}\n  initial"), [],
     ["scenario.trajectory.theta_d.unit", "'grad'"]),
    ("duration-in-metres", sub(S, "duration: {value: 0.01, unit: s}",
                               "duration: {value: 10, unit: m}"), [],
     ["scenario.duration.unit", "'m'", "time"]),
    ("omega-in-m/s", both(sub(S, CONSTANT, SINE), sub(S, "unit: rad/s}", "unit: m/s}")), [],
     ["scenario.trajectory.omega.unit", "'m/s'", "angular rate"]),
    ("gravity-in-ft/s2", sub(R, "{value: 9.81, unit: m/s^2}", "{value: 32.2, unit: ft/s^2}"), [],
     ["robot.yaml", "robot.gravity.unit", "'ft/s^2'", "m/s^2"]),
    ("rate-in-rad", sub(S, "rate: {value: 1000, unit: Hz}", "rate: {value: 1000, unit: rad}"),
     [], ["scenario.controller.rate.unit", "'rad'", "frequency"]),
    ("unit-missing", sub(S, "duration: {value: 0.01, unit: s}", "duration: {value: 0.01}"), [],
     ["scenario.duration", "missing key 'unit'"]),
    ("unit-on-a-gain", sub(G, "K_p: [18.0, 18.0, 0.5, 0.5, 0.5, 0.5]",
                           "K_p: {value: [18.0, 18.0, 0.5, 0.5, 0.5, 0.5], unit: Nm}"), [],
     ["gains.yaml", "controller.K_p.unit", "'Nm'", "no unit"]),
    # ---- numbers
    ("string-number", sub(R, "{value: 9.81, unit: m/s^2}", '{value: "9.81", unit: m/s^2}'), [],
     ["robot.gravity", "'9.81'", "expected a number"]),
    ("integer-beyond-float", sub(S, "duration: {value: 0.01, unit: s}",
                                 "duration: {value: 1" + "0" * 400 + ", unit: s}"), [],
     ["scenario.duration", "1" + "0" * 400, "finite"]),
    ("integer-too-long", sub(S, "duration: {value: 0.01, unit: s}",
                             "duration: {value: 1" + "0" * 5000 + ", unit: s}"), [],
     ["s.yaml:3", "an integer of 5001 characters is too long"]),
    ("duplicate-key", sub(S, "  robot: robot.yaml\n", "  duration: 5\n  robot: robot.yaml\n"), [],
     ["s.yaml", "duplicate key 'duration'", "line 3", "line 4"]),
    ("duplicate-robot-key", sub(R, "      M:    {value: 0.5,    unit: kg}      # link mass\n",
                                "      M:    {value: 0.5,    unit: kg}\n      M: 5\n"), [],
     ["robot.yaml", "duplicate key 'M'"]),
    # ---- physical ranges
    ("mass-negative", sub(R, "      M:    {value: 0.5,    unit: kg}      # link mass",
                          "      M:    {value: -0.5,    unit: kg}"), [],
     ["robot.links.link1.M", "-0.5", "> 0"]),
    ("mode-v-huge", sub(R, "v:       {value: [0.069, 0.12], unit: kg}",
                        "v:       {value: [69.0, 0.12], unit: kg}"), [],
     ["robot.links.link1.v[0]", "69.0"]),
    ("mode-w-nan", sub(R, "w:       {value: [0.026, 0.0405], unit: kg*m}",
                       "w:       {value: [.nan, 0.0405], unit: kg*m}"), [],
     ["robot.links.link1.w[0]", "nan", "finite"]),
    ("mode-phi-huge", sub(R, "phi_e:   {value: [0.39, 0.36],  unit: \"1\"}",
                          "phi_e:   {value: [390, 0.36],  unit: \"1\"}"), [],
     ["robot.links.link1.phi_e[0]", "390"]),
    ("mode-frequency-zero", sub(R, "f_mode:  {value: [1.40, 5.10],  unit: Hz}",
                                "f_mode:  {value: [0, 5.10],  unit: Hz}"), [],
     ["robot.links.link1.f_mode[0]", "0", "> 0"]),
    ("gravity-huge", sub(R, "{value: 9.81, unit: m/s^2}", "{value: 981, unit: m/s^2}"), [],
     ["robot.gravity", "981", "<= 100"]),
    ("com-beyond-link", sub(R, "      d:    {value: 0.25,   unit: m}       # distance",
                            "      d:    {value: 2.5,   unit: m}       # distance"), [],
     ["robot.links.link1.d", "2.5", "<= 0.5"]),
    ("gain-negative", sub(G, "K_p: [18.0,", "K_p: [-18.0,"), [],
     ["gains.yaml", "controller.K_p[0]", "-18.0", "> 0"]),
    ("beta-negative", sub(G, "beta: 1.0e-3", "beta: -1e-3"), [],
     ["controller.beta[0]", "-0.001", ">= 0"]),
    ("eps-zero", sub(G, "eps: 1.0e-5", "eps: 0"), [], ["controller.eps[0]", "0", "> 0"]),
    ("rate-not-whole-ns", sub(S, "rate: {value: 1000, unit: Hz}", "rate: {value: 3000, unit: Hz}"),
     [], ["scenario.controller.rate", "3000", "whole number of nanoseconds"]),
    ("rate-2MHz", sub(S, "rate: {value: 1000, unit: Hz}", "rate: {value: 2, unit: MHz}"), [],
     ["scenario.controller.rate", "2", "<= 1e+06 Hz"]),
    ("duration-negative", sub(S, "duration: {value: 0.01, unit: s}",
                              "duration: {value: -200, unit: ms}"), [],
     ["scenario.duration", "-200", "> 0"]),
    ("delta0-beyond-bound", sub(S, "    theta: {value: [-90.0, 0.0], unit: deg}\n",
                                "    theta: {value: [-90.0, 0.0], unit: deg}\n"
                                "    delta: {value: [0.3, 0, 0, 0], unit: m}\n"), [],
     ["scenario.initial_state.delta[0]", "0.3", "<= 0.2"]),
    ("damping-negative", sub(S, "structural_damping_factor: 0.1", "structural_damping_factor: -1"),
     [], ["scenario.plant.structural_damping_factor", "-1"]),
    # ---- files that are no YAML mapping
    ("binary-scenario", put(S, b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe"), [],
     ["s.yaml", "not a YAML text file"]),
    ("binary-robot", put(R, bytes(range(256))), [], ["robot.yaml", "not a YAML text file"]),
    ("empty-scenario", put(S, ""), [], ["s.yaml", "empty"]),
    ("list-scenario", put(S, "- a\n- b\n"), [], ["s.yaml", "top level must be a mapping"]),
    ("malformed-yaml", put(S, "scenario: {name: [unclosed\n"), [], ["s.yaml", "malformed YAML"]),
    ("tab-indented", put(S, "scenario:\n\tname: x\n"), [], ["s.yaml:2", "malformed YAML"]),
    ("missing-robot-file", sub(S, "robot: robot.yaml", "robot: nope.yaml"), [],
     ["'nope.yaml'", "not found"]),
    ("robot-is-a-directory", both(sub(S, "robot: robot.yaml", "robot: adir"), put("adir/", None)),
     [], ["adir", "is a directory"]),
    # ---- table trajectories (CSV)
    ("table-missing", sub(S, CONSTANT, TABLE), [],
     ["scenario.trajectory.file", "traj.csv", "cannot read table", "not found"]),
    ("table-not-numbers", table("0, -90, 0\n1, abc, 0\n"), [],
     ["scenario.trajectory.file", "traj.csv", "abc"]),
    ("table-nan-rate", table("0, -90, 0, 0, 0\n1, -80, 5, nan, 5\n"), [],
     ["traj.csv", "row 2", "dtheta_d1", "nan", "finite"]),
    ("table-inf-acceleration", table("0, -90, 0, 0, 0, 0, 0\n1, -80, 5, 1, 1, 0, inf\n"), [],
     ["traj.csv", "ddtheta_d2", "inf"]),
    ("table-4-columns", table("0, -90, 0, 1\n1, -80, 5, 1\n"), [],
     ["traj.csv", "4 columns"]),
    ("table-one-row", table("0, -90, 0\n"), [], ["traj.csv", "at least 2 rows", "1"]),
    ("table-time-backwards", table("0, -90, 0\n2, -80, 5\n1, -70, 5\n"), [],
     ["traj.csv", "row 3", "column t", "1.0 after 2.0"]),
    ("table-binary", table(b"\xff\xfe\x00\x01garbage"), [],
     ["traj.csv", "cannot read table"]),
    ("table-empty", table(""), [], ["traj.csv", "columns"]),
    # ---- options
    ("duration-1e300", None, ["--duration", "1e300"], ["--duration", "1e+300", "<= 9.2e+09 s"]),
    ("duration-nan", None, ["--duration", "nan"], ["--duration", "nan"]),
    ("duration-negative-option", None, ["--duration", "-1"], ["--duration", "-1", "> 0"]),
    ("duration-not-a-number", None, ["--duration", "abc"], ["--duration", "'abc'"]),
    ("rate-1e9", None, ["--rate", "1e9"], ["--rate", "1000000000", "<= 1e+06 Hz"]),
    ("law-option", None, ["--law", "3.3"], ["--law", "'3.3'"]),
    ("log-rate", None, ["--log-rate", "3"], ["log-rate", "3"]),
    ("out-is-a-file", put("file.txt", "x"), ["--out", "{tmp}/file.txt"],
     ["--out", "file.txt", "exists and is not a directory"]),
    ("out-below-a-file", put("file.txt", "x"), ["--out", "{tmp}/file.txt/run"],
     ["--out", "file.txt/run", "not a writable directory"]),
    ("out-in-proc", None, ["--out", "/proc/flexarm-run"],
     ["--out", "/proc/flexarm-run", "not a writable directory"]),
    ("scenario-missing", None, ["--scenario", "{tmp}/nope.yaml"], ["nope.yaml", "not found"]),
    ("scenario-directory", None, ["--scenario", "{tmp}/"], ["is a directory"]),
]
FILE_CASES = [c for c in CASES if c[1] is not None and not c[2]]


def make_files(tmp: Path, edit) -> Path:
    files = {S: SCENARIO, R: (CONFIG_DIR / "robot_appendix6.yaml").read_text(),
             G: (CONFIG_DIR / "gains_paper.yaml").read_text()}
    if edit is not None:
        edit(files)
    for name, content in files.items():
        if name.endswith("/"):
            (tmp / name).mkdir()
        elif isinstance(content, bytes):
            (tmp / name).write_bytes(content)
        else:
            (tmp / name).write_text(content)
    return tmp / S


def one_line(r: subprocess.CompletedProcess, words, tmp: Path) -> str:
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w.replace("{tmp}", str(tmp)) in lines[0], (w, lines[0])
    return lines[0]


@pytest.mark.parametrize("edit, args, words", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_simulate_refuses_in_one_line(tmp_path, edit, args, words):
    scen = make_files(tmp_path, edit)
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    cmd = [str(SIMULATE), "--scenario", str(scen), "--out", str(tmp_path / "out"), "--quiet"]
    if "--scenario" in args:
        cmd[1:3] = []
    r = subprocess.run(cmd + args, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "FLEXARM_SETUP_QUIET": "1"})
    assert r.returncode == 2, (r.returncode, r.stderr)
    one_line(r, words, tmp_path)


def test_the_base_case_runs(tmp_path):
    """The valid files every case starts from do run (so each refusal is the edit's doing)."""
    scen = make_files(tmp_path, None)
    r = subprocess.run([str(SIMULATE), "--scenario", str(scen), "--out", str(tmp_path / "out"),
                        "--quiet", "--no-mcap"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "run.csv").is_file()


@pytest.fixture(scope="module")
def installed():
    subprocess.run(["bash", str(REPO / "scripts" / "setup")], check=True, timeout=900,
                   env={**os.environ, "FLEXARM_SETUP_QUIET": "1"})
    return REPO / "ros_ws" / "install"


NODE_CASES = [c for c in FILE_CASES if c[0] in (
    "unknown-section", "law-3.10", "bare-theta", "duplicate-key", "binary-scenario",
    "binary-robot", "mode-w-nan", "table-nan-rate", "table-not-numbers", "gravity-in-ft/s2",
    "empty-scenario", "robot-is-a-directory")]


@pytest.mark.parametrize("node", ["plant", "controller"])
@pytest.mark.parametrize("edit, words", [(c[1], c[3]) for c in NODE_CASES],
                         ids=[c[0] for c in NODE_CASES])
def test_nodes_refuse_the_same_files(installed, ros_env, tmp_path, node, edit, words):
    scen = make_files(tmp_path, edit)
    pkg = f"flexarm_{node}"
    r = subprocess.run([str(installed / pkg / "lib" / pkg / f"{node}_node"), "--ros-args",
                        "-p", f"scenario:={scen}"], env=ros_env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, (r.returncode, r.stderr)
    line = one_line(r, words, tmp_path)
    assert "parameter scenario" in line
