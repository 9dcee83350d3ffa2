"""Invalid parameter files are refused with the key and the value named."""
import math
from pathlib import Path

import pytest
import yaml

from flexarm_msgs_cfg.params import CONFIG_DIR, ParameterError, SCENARIO_DIR
from flexarm_msgs_cfg.robot import load_robot
from flexarm_msgs_cfg.scenario import PAPER_SCENARIOS, load_controller, load_scenario

ROBOT = CONFIG_DIR / "robot_appendix6.yaml"


def edited(tmp_path: Path, src: Path, edit, name=None) -> Path:
    data = yaml.safe_load(src.read_text())
    edit(data)
    out = tmp_path / (name or src.name)
    out.write_text(yaml.safe_dump(data))
    return out


def link1(d):
    return d["robot"]["links"]["link1"]


@pytest.mark.parametrize("edit, key, value", [
    (lambda d: link1(d).pop("M"), "robot.links.link1.M", "missing"),
    (lambda d: link1(d).update(M={"value": -0.5, "unit": "kg"}), "robot.links.link1.M", "-0.5"),
    (lambda d: link1(d).update(M={"value": 0, "unit": "kg"}), "robot.links.link1.M", "0"),
    (lambda d: link1(d).update(l={"value": ".nan", "unit": "m"}), "robot.links.link1.l", "'.nan'"),
    (lambda d: link1(d).update(l={"value": float("nan"), "unit": "m"}), "robot.links.link1.l", "nan"),
    (lambda d: link1(d).update(f_mode={"value": [1.4, -5.1], "unit": "Hz"}),
     "robot.links.link1.f_mode[1]", "-5.1"),
    (lambda d: link1(d).update(phi_e={"value": [0.39], "unit": "1"}), "robot.links.link1.phi_e",
     "[0.39]"),
    (lambda d: d["robot"].update(gravity={"value": "9.81", "unit": "m/s^2"}), "robot.gravity",
     "'9.81'"),
    (lambda d: d["robot"]["payload"].update(Mp={"value": True}), "robot.payload.Mp", "True"),
    (lambda d: d["robot"]["damping"].update(structural_factor={"value": math.inf}),
     "robot.damping.structural_factor", "inf"),
])
def test_robot_file_errors_name_key_and_value(tmp_path, edit, key, value):
    path = edited(tmp_path, ROBOT, edit)
    with pytest.raises(ParameterError) as exc:
        load_robot(path)
    msg = str(exc.value)
    assert key in msg and value in msg and path.name in msg


def test_malformed_yaml_is_refused(tmp_path):
    bad = tmp_path / "robot.yaml"
    bad.write_text("robot: {links: [unclosed\n")
    with pytest.raises(ParameterError, match="malformed YAML"):
        load_robot(bad)
    bad.write_text("- just\n- a list\n")
    with pytest.raises(ParameterError, match="mapping"):
        load_robot(bad)


def test_missing_file_is_refused():
    with pytest.raises(ParameterError, match="not found"):
        load_robot("no_such_robot.yaml")


@pytest.mark.parametrize("edit, key", [
    (lambda d: d["controller"].update(K_p=[18, 18, 0.5, 0.5, 0.5]), "controller.K_p"),
    (lambda d: d["controller"].update(K_p=[18, float("nan"), 0.5, 0.5, 0.5, 0.5]), "controller.K_p[1]"),
    (lambda d: d["controller"].update(Lambda=[1, 1, 0.1, 0.1, 0.1, -0.1]), "controller.Lambda[5]"),
    (lambda d: d["controller"].update(eps=0.0), "controller.eps[0]"),
    (lambda d: d["controller"].update(law="3.3"), "controller.law"),
    (lambda d: d["controller"].update(discretization="euler"), "controller.discretization"),
    (lambda d: d["controller"].update(rate={"value": -1, "unit": "Hz"}), "controller.rate"),
    (lambda d: d["controller"].update(rate=3000.0), "controller.rate"),   # not whole ns
])
def test_gains_file_errors(tmp_path, edit, key):
    path = edited(tmp_path, CONFIG_DIR / "gains_paper.yaml", edit)
    with pytest.raises(ParameterError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_controller(path)


@pytest.mark.parametrize("edit, key", [
    (lambda d: d["scenario"].pop("duration"), "scenario.duration"),
    (lambda d: d["scenario"]["initial_state"].update(theta={"value": [-90, 0], "unit": "grad"}),
     "scenario.initial_state.theta.unit"),
    (lambda d: d["scenario"]["controller"].update(law=3.2), None),   # a number is fine
    (lambda d: d["scenario"]["plant"].update(structural_damping_factor=-1.0),
     "scenario.plant.structural_damping_factor"),
])
def test_scenario_file_errors(tmp_path, edit, key):
    path = edited(tmp_path, SCENARIO_DIR / "paper-3.1-constant.yaml", edit, "mine.yaml")
    if key is None:
        assert load_scenario(path).controller.law == "3.2"
        return
    with pytest.raises(ParameterError, match=key.replace(".", r"\.")):
        load_scenario(path)


@pytest.mark.parametrize("name", PAPER_SCENARIOS)
def test_paper_scenarios_load(name):
    s = load_scenario(name)
    assert s.name == name and s.duration == 20.0
    assert s.controller.rate_hz == 10000 and s.controller.discretization == "direct"
    assert s.controller.law == name[6:9]
    assert s.x0[0] == pytest.approx(-math.pi / 2) and not s.x0[1:].any()
    pm = s.plant_model()
    assert (pm.D[2:] > 0).all() == ("3.1" in name)
    # the report's law-3.2 runs: no structural damping in plant and controller model,
    # D_Delta takes the old values 0.1 sqrt(k)
    cm = s.controller_model(pm)
    assert (cm.D == pm.D).all()
    assert s.controller.D_Delta_for(pm) == pytest.approx(0.1 * (pm.K ** 0.5))


def test_overrides_are_validated():
    s = load_scenario("paper-3.1-constant")
    with pytest.raises(ParameterError, match="rate"):
        s.with_overrides(rate_hz=-5)
    with pytest.raises(ParameterError, match="discretization"):
        s.with_overrides(discretization="magic")
    with pytest.raises(ParameterError, match="duration"):
        s.with_overrides(duration=float("nan"))


# ---------------------------------------------------------------------------- the parameter table
def test_every_parameter_default_is_valid_and_documented():
    from flexarm_msgs_cfg import contract
    for p in contract.PARAMETERS:
        assert p.type in ("string", "double", "int", "double_array", "bool"), p.name
        assert p.description, p.name
        v = p.check(p.default)
        assert v == p.default or (v == [] and p.default == []), p.name
        if p.type in ("double", "int", "double_array"):
            assert p.min is not None or p.above is not None, f"{p.name}: no lower bound"
        if p.type == "double_array":
            assert p.length, p.name


def test_parameter_table_matches_the_scenario_limits():
    from flexarm_msgs_cfg import contract, scenario
    assert contract.parameter("rate").max == scenario.RATE_MAX
    assert contract.parameter("rate").min == scenario.RATE_MIN
    assert contract.parameter("duration").max == scenario.DURATION_MAX
    assert set(contract.parameter("law").choices) == {""} | set(scenario.LAW_NAMES)
    assert set(contract.parameter("discretization").choices) == \
        {""} | set(scenario.DISCRETIZATION_NAMES)


@pytest.mark.parametrize("name, value, words", [
    ("rate", -5.0, ["rate", "-5.0", ">= 1 Hz"]),
    ("rate", 3000.7, ["rate", "3000.7", "whole number of nanoseconds"]),
    ("rate", True, ["rate", "True", "expected a finite double"]),
    ("duration", math.nan, ["duration", "nan", "finite"]),
    ("law", 3.3, ["law", "3.3", "not one of"]),
    ("K_p", [1.0, 2.0], ["K_p", "[1.0, 2.0]", "expected 6 values"]),
    ("Lambda", [1, 1, 1, 1, 1, -1], ["Lambda", "-1.0", "[5] must be > 0"]),
    ("beta", [0, 0, 0, math.inf], ["beta", "inf", "[3] must be finite"]),
    ("stale_periods", 2.5, ["stale_periods", "2.5", "integer"]),
    ("exit_at_end", 1, ["exit_at_end", "1", "bool"]),
    ("scenario", "  ", ["scenario", "must not be empty"]),
])
def test_parameter_check_refuses_with_name_and_value(name, value, words):
    from flexarm_msgs_cfg import contract
    with pytest.raises(ParameterError) as exc:
        contract.parameter(name).check(value)
    assert all(w in str(exc.value) for w in words), str(exc.value)


def test_parameter_check_converts():
    from flexarm_msgs_cfg import contract
    assert contract.parameter("rate").check(1000) == 1000.0
    assert contract.parameter("rate").check(0) == 0.0          # 0 = the scenario's
    assert contract.parameter("law").check(3.1) == "3.1"       # -p law:=3.1 is a double
    assert contract.parameter("K_p").check(None) == []         # rcl: [] = not set
    assert contract.parameter("min_subscribers").check(2.0) == 2


def test_docs_parameter_table_is_generated_from_the_table():
    from flexarm_msgs_cfg import contract
    doc = Path(__file__).resolve().parents[2] / "docs" / "nodes.md"
    text = doc.read_text(encoding="utf-8")
    assert contract.docs_with_parameters(text) == text, \
        "docs/nodes.md is stale: run python -m flexarm_msgs_cfg.contract docs/nodes.md"
    for p in contract.PARAMETERS:
        assert f"| `{p.name}` |" in text


# ---------------------------------------------------------------------------- the loader
def test_numbers_in_any_yaml_spelling():
    from flexarm_msgs_cfg.params import check_number, parse_yaml
    d = parse_yaml("a: 1e-9\nb: 1_000\nc: .5\nd: +2\ne: -1.5E+3\nf: 1_000.5\ng: .inf\n"
                   "h: '1e-9'\ni: 3.10\n")
    assert d["a"] == 1e-9 and d["b"] == 1000 and d["c"] == 0.5 and d["d"] == 2
    assert d["e"] == -1500.0 and d["f"] == 1000.5 and d["g"] == math.inf
    assert d["h"] == "1e-9"                     # quoted: a string, as YAML says
    assert d.texts["i"] == "3.10"               # the text of a scalar is kept (law: 3.10)
    big = parse_yaml("a: 1" + "0" * 400 + "\n")["a"]       # an int beyond the float range
    with pytest.raises(ParameterError, match=r"^a: must be finite, got 10{400}$"):
        check_number("a", big)
    with pytest.raises(ParameterError, match=r"^f\.yaml:2: malformed YAML: an integer of 5001 "
                                             r"characters is too long to read$"):
        parse_yaml("b: 1\na: 1" + "0" * 5000 + "\n", "f.yaml")   # beyond Python's int limit


def test_duplicate_key_names_both_lines():
    from flexarm_msgs_cfg.params import parse_yaml
    with pytest.raises(ParameterError, match=r"f\.yaml: duplicate key 'rate' \(line 3 and line 5\)"):
        parse_yaml("controller:\n  law: '3.1'\n  rate: 1000\n  K_p: 1\n  rate: 10000\n", "f.yaml")


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


BASE = """scenario:
  duration: {value: 200, unit: ms}
  controller: {law: "3.1", discretization: sampled, rate: {value: 1, unit: kHz}, eps: 1e-9}
  trajectory:
    kind: sine
    offset: {value: [-90, 0], unit: deg}
    amplitude: {value: [10, 10], unit: deg}
    omega: {value: [57.29577951308232, 0], unit: deg/s}
    phase: [0, 0]
  initial_state:
    theta: {value: [-1.5707963267948966, 0], unit: rad}
    delta: {value: [10, 0, 0, 0], unit: mm}
    dtheta: {value: [0, 1], unit: rpm}
"""


def test_units_are_honoured(tmp_path):
    s = load_scenario(write(tmp_path, "u.yaml", BASE))
    assert s.duration == pytest.approx(0.2)                     # 200 ms, not 200 s
    assert s.controller.rate_hz == 1000.0                       # 1 kHz
    assert s.controller.eps == (1e-9,) * 4                      # 1e-9 is a number
    assert s.trajectory.offset == pytest.approx((-math.pi / 2, 0.0))
    assert s.trajectory.omega == pytest.approx((1.0, 0.0))      # 57.3 deg/s = 1 rad/s
    assert s.trajectory.phase == (0.0, 0.0)                     # a bare 0 is 0 in any unit
    assert s.x0[2] == pytest.approx(0.01)                       # 10 mm
    assert s.x0[7] == pytest.approx(2 * math.pi / 60)           # 1 rpm


@pytest.mark.parametrize("old, new, words", [
    ("  controller:", "  controler:", ["u.yaml:3", "scenario.controler", "`controller`"]),
    ('law: "3.1"', "law: 3.10", ["controller.law", "'3.10'"]),
    ('law: "3.1"', "law: 3.1", None),                           # the YAML number 3.1 is fine
    ("phase: [0, 0]", "phase: [0, 90]", ["trajectory.phase", "without a unit"]),
    ("unit: ms}", "unit: parsec}", ["scenario.duration.unit", "'parsec'", "time"]),
    ("unit: deg/s}", "unit: Hz}", ["trajectory.omega.unit", "'Hz'", "angular rate"]),
    ("{value: 1, unit: kHz}", "{value: 1, unit: kHz, scale: 2}", ["u.yaml:3", "rate.scale", "unknown key"]),
    ("{value: [10, 0, 0, 0], unit: mm}", "{value: [300, 0, 0, 0], unit: mm}",
     ["initial_state.delta[0]", "300 (= 0.3 m)", "<= 0.2 m"]),
])
def test_scenario_schema(tmp_path, old, new, words):
    assert old in BASE
    path = write(tmp_path, "u.yaml", BASE.replace(old, new, 1))
    if words is None:
        assert load_scenario(path).controller.law == "3.1"
        return
    with pytest.raises(ParameterError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert all(w in msg for w in words) and "\n" not in msg, msg


def test_loader_refuses_what_is_no_yaml_in_one_line(tmp_path):
    from flexarm_msgs_cfg.params import load_yaml
    cases = [(b"\x89PNG\r\n\x1a\n\xff", "not a YAML text file"), (b"", "empty file"),
             (b"a: [1,\n", "malformed YAML"), (b"a: 1\x00\n", "NUL")]
    for i, (raw, words) in enumerate(cases):
        p = tmp_path / f"f{i}.yaml"
        p.write_bytes(raw)
        with pytest.raises(ParameterError, match=words) as exc:
            load_yaml(p)
        assert "\n" not in str(exc.value)
    with pytest.raises(ParameterError, match="is a directory"):
        load_scenario(tmp_path)


# ---------------------------------------------------------------------------- self-contained
def test_scenario_keeps_the_robot_and_never_rereads_it(tmp_path):
    import shutil
    robot = tmp_path / "r.yaml"
    shutil.copy(ROBOT, robot)
    text = (SCENARIO_DIR / "paper-3.1-constant.yaml").read_text().replace(
        "robot: robot_appendix6.yaml", f"robot: {robot}")
    s = load_scenario(write(tmp_path, "s.yaml", text))
    robot.unlink()                                  # the file is gone: the scenario has it all
    pm = s.plant_model()
    assert pm is s.plant_model()                    # derived once
    assert pm.gravity == 9.81 and s.robot.link2.f_mode == (5.21, 32.46)


def _rerun_identical(s):
    """Scenario -> dict -> YAML text -> Scenario gives the same dict and a bit-identical run."""
    import numpy as np
    from flexarm_msgs_cfg.params import parse_yaml
    from flexarm_msgs_cfg.scenario import Scenario
    from flexarm_tools.sim.simulation import simulate
    text = yaml.safe_dump(s.to_dict(), sort_keys=False)
    back = Scenario.from_dict(parse_yaml(text, "round-trip"))
    assert back.to_dict() == s.to_dict()
    assert np.array_equal(back.x0, s.x0)
    a, b = simulate(s), simulate(back)
    assert a.log.shape == b.log.shape and a.log.shape[0] > 10
    assert np.array_equal(a.log, b.log, equal_nan=True)      # bit for bit
    return back


def test_round_trip_is_bit_identical_sine():
    s = load_scenario("paper-3.2-sine").with_overrides(duration=0.05, rate_hz=1000.0,
                                                       discretization="sampled")
    back = _rerun_identical(s)
    assert back.robot == s.robot and back.controller.D_Delta_factor == 0.1


def test_round_trip_is_bit_identical_table(tmp_path):
    import numpy as np
    t = np.linspace(0, 0.1, 11)
    rows = np.column_stack([t, -90 + 20 * t, 10 * t ** 2, np.full_like(t, 20), 20 * t])
    np.savetxt(tmp_path / "traj.csv", rows, delimiter=",")
    text = (SCENARIO_DIR / "paper-3.1-constant.yaml").read_text()
    text = text.replace("    kind: constant\n    theta_d: {value: [-45.0, 0.0], unit: deg}\n",
                        "    {kind: table, file: traj.csv, unit: deg}\n")
    s = load_scenario(write(tmp_path, "t.yaml", text)).with_overrides(
        duration=0.05, rate_hz=1000.0, discretization="sampled")
    assert s.trajectory.kind == "table" and s.trajectory.t.shape == (11,)
    assert s.trajectory.dtheta[0, 0] == pytest.approx(math.radians(20))
    (tmp_path / "traj.csv").unlink()               # the table's samples are in the scenario
    back = _rerun_identical(s)
    assert np.array_equal(back.trajectory.theta, s.trajectory.theta)


def test_docs_list_the_units():
    from flexarm_msgs_cfg.params import units_markdown
    doc = Path(__file__).resolve().parents[2] / "docs" / "parameters.md"
    assert units_markdown() in doc.read_text(encoding="utf-8")


def test_a_file_read_again_gives_its_new_content_and_a_copy_of_its_own(tmp_path):
    """load_yaml keeps what it parsed by the file's bytes: an edit of the same size within the
    file system's timestamp granularity is still read anew; callers never share the mapping."""
    from flexarm_msgs_cfg.params import load_yaml
    p = tmp_path / "f.yaml"
    p.write_text("a: {b: 1.5}\n")
    first = load_yaml(p)
    first["a"]["b"] = 9.0                                 # a caller changes its own copy
    assert load_yaml(p)["a"]["b"] == 1.5
    p.write_text("a: {b: 2.5}\n")                         # same size, at once
    assert load_yaml(p)["a"]["b"] == 2.5
    p.write_text("a: 1\na: 2\n")
    for _ in range(2):                                    # an error is raised every time
        with pytest.raises(ParameterError, match="duplicate key 'a'"):
            load_yaml(p)
