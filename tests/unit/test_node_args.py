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


def test_namespaced_parameters_file_is_read_as_rcl_reads_it(tmp_path):
    """rcl takes a node entry nested under namespaces (``robot: {flexarm_plant:
    {ros__parameters: ...}}`` is the node /robot/flexarm_plant): such a file is a parameters
    file, and its scenario is the one the check loads; a ``ros__parameters`` key inside a
    node's parameters is a parameter, not a node entry."""
    f = tmp_path / "ns.yaml"
    f.write_text("robot:\n  arm1:\n    flexarm_plant:\n      ros__parameters:\n"
                 "        scenario: nested.yaml\n        rate: 250.0\n")
    assert scenario_argument(["--ros-args", "--params-file", str(f)]) == "nested.yaml"
    from flexarm_msgs_cfg.params import load_yaml, ros_parameter_entries
    assert ros_parameter_entries(load_yaml(f)) == [
        ("/robot/arm1/flexarm_plant", {"scenario": "nested.yaml", "rate": 250.0})]
    g = tmp_path / "inner.yaml"
    g.write_text("settings:\n  ros__parameters_note: 1\n  group:\n    x: 1\n")
    assert ros_parameter_entries(load_yaml(g)) == []


def test_node_refuses_a_scenario_given_as_params_file_before_ros(capsys, monkeypatch):
    """The node's own check (node_support.run_main): a scenario file as --params-file is one
    line and exit code 2, before rclpy.init (rcl would apply nothing of it and the node would
    wait for a plant on its default scenario); the node is not built."""
    import signal
    from flexarm_msgs_cfg import node_support
    from flexarm_msgs_cfg.params import find_config
    monkeypatch.setattr(signal, "signal", lambda *a: None)   # run_main installs the nodes'
    monkeypatch.setattr(node_support.rclpy, "init",
                        lambda **kw: pytest.fail("rclpy.init reached"))
    scen = str(find_config("scenarios/paper-3.2-sine.yaml"))
    built = []
    code = node_support.run_main("flexarm_controller", built.append,
                                 ["controller_node", "--ros-args", "--params-file", scen])
    err = capsys.readouterr().err
    assert code == 2 and not built
    assert err.count("\n") == 1 and "a scenario file, not a ROS 2 parameters file" in err


def test_good_scenario_as_params_file_is_refused_on_first_use(tmp_path, monkeypatch, capsys):
    """A valid scenario given as --params-file is as wrong as a bad one (rcl applies nothing of
    it). On first use the light check cannot judge its physics (numba's stand-in raises
    precheck.NotJudged): the file is still refused in one line, not passed on to minutes of
    setup; a scenario under another suffix is read as given, not looked up as NAME.yaml."""
    from flexarm_msgs_cfg import scenario
    from flexarm_msgs_cfg.params import find_config
    good = find_config("scenarios/paper-3.2-sine.yaml").read_text()
    txt = tmp_path / "s.txt"
    txt.write_text(good.replace("  controller:", "  controler:"))
    args = ["flexarm_controller", "controller_node", "--ros-args", "--params-file", str(txt)]
    assert precheck.check("flexarm_tools.ops.node_args", args) == precheck.BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "controler" in err and "not found" not in err

    def unjudged(*a, **kw):
        raise precheck.NotJudged("kernel needs numba")
    monkeypatch.setattr(scenario.Scenario, "from_dict", classmethod(unjudged))
    ok = tmp_path / "ok.yaml"
    ok.write_text(good)
    args[-1] = str(ok)
    assert precheck.check("flexarm_tools.ops.node_args", args) == precheck.BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a scenario file, not a ROS 2 parameters file" in err


def test_a_params_file_that_refers_to_itself_is_refused_at_once(tmp_path):
    """YAML aliases make a short file a deep graph (level k is a mapping of four aliases of
    level k - 1: 4^16 paths to depth 16 in 17 lines); the search for node entries visits each
    mapping once and refuses the file (it has no ros__parameters) instead of running for hours."""
    import threading

    from flexarm_msgs_cfg.params import ParameterError
    f = tmp_path / "loop.yaml"
    f.write_text("l0: &l0 {x: 1}\n" + "".join(
        f"l{k}: &l{k} {{a: *l{k - 1}, b: *l{k - 1}, c: *l{k - 1}, d: *l{k - 1}}}\n"
        for k in range(1, 18)))
    result = []

    def check():
        try:
            scenario_argument(["--ros-args", "--params-file", str(f)])
        except ParameterError as exc:
            result.append(str(exc))
    t = threading.Thread(target=check, daemon=True)
    t.start()
    t.join(60)        # without `seen`: 4^16 calls, hours (not a slow machine's seconds)
    assert result and "not a ROS 2 parameters file" in result[0]
