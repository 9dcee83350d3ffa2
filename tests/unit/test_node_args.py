"""scripts/ros2run's first-use check (ops/node_args.py): the node's scenario parameter found
among ROS arguments, and a bad scenario file refused in one line with exit code 2 before any
setup; a good one passes the check (the real run then decides the rest)."""
import pytest

from flexarm_tools import precheck
from flexarm_tools.ops.node_args import scenario_argument

pytestmark = pytest.mark.unit


def test_scenario_found_in_params_and_files(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n    scenario: from_file.yaml\n    rate: 250.0\n")
    assert scenario_argument(["--ros-args", "-p", "rate:=1.0"]) is None
    assert scenario_argument(["--ros-args", "--params-file", str(f)]) == "from_file.yaml"
    # the last one given wins; arguments outside --ros-args are the program's own
    assert scenario_argument(["--ros-args", "--params-file", str(f), "-p",
                              "scenario:=x.yaml"]) == "x.yaml"
    assert scenario_argument(["-p", "scenario:=y.yaml"]) is None


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.replace("  controller:", "  controler:"), ["controler", "did you mean"]),
    (lambda t: t.replace("theta: {value: [-90.0, 0.0], unit: deg}", "theta: [-90.0, 0.0]"),
     ["angle without a unit"]),
])
def test_bad_scenario_refused_before_setup(tmp_path, capsys, edit, words):
    from flexarm_msgs_cfg.params import find_config
    good = find_config("scenarios/paper-3.2-sine.yaml").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(edit(good))
    assert bad.read_text() != good
    args = ["flexarm_plant", "plant_node", "--ros-args", "-p", f"scenario:={bad}"]
    assert precheck.check("flexarm_tools.ops.node_args", args) == precheck.BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.yaml" in err and all(w in err for w in words)
    args[-1] = "scenario:=paper-3.2-sine"
    assert precheck.check("flexarm_tools.ops.node_args", args) == precheck.PASSED
    # the scenario file given as --params-file: rcl would apply nothing of it (no
    # ros__parameters), and the node ran its default scenario waiting for a plant
    args = ["flexarm_controller", "controller_node", "--ros-args", "--params-file", str(bad)]
    assert precheck.check("flexarm_tools.ops.node_args", args) == precheck.BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"-p scenario:={bad}" in err and all(w in err for w in words)


def test_a_file_without_ros_parameters_is_refused(tmp_path):
    from flexarm_msgs_cfg.params import ParameterError, find_config
    with pytest.raises(ParameterError, match="a scenario file, not a ROS 2 parameters file"):
        scenario_argument(["--ros-args", "--params-file",
                           str(find_config("scenarios/paper-3.2-sine.yaml"))])
    f = tmp_path / "g.yaml"
    f.write_text("controller:\n  law: '3.2'\n")
    with pytest.raises(ParameterError, match="not a ROS 2 parameters file.*controller"):
        scenario_argument(["--ros-args", "--params-file", str(f)])
