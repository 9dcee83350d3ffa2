"""The launch file (flexarm_tools/launch/flexarm.launch.py, issue 12 item 3), parsed and expanded.

ros2 launch and launch_ros are not on the package index as wheels, so they cannot run here. The
file is checked in two ways instead: statically (it imports only names of the Jazzy launch /
launch_ros API; the list below is taken from launch/actions/__init__.py and friends of the
Jazzy sources), and by expanding it with recording stand-ins of those classes: every declared
argument, the actions the launch description yields for given arguments (which nodes, with which
parameters and arguments) and its event handlers. The parameters it hands the nodes are
compared with what scripts/run writes for the same options.
"""
from __future__ import annotations

import ast
import contextlib
import importlib.util
import io
import re
import sys
import types
from pathlib import Path

import pytest
import yaml

from flexarm_msgs_cfg import contract
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_tools.ops import launcher

LAUNCH_FILE = Path(__file__).resolve().parents[2] / "flexarm_tools" / "launch" / "flexarm.launch.py"

# The public API of launch / launch_ros (Jazzy) the file may use.
API = {
    "launch": {"LaunchDescription", "LaunchContext"},
    "launch.actions": {"DeclareLaunchArgument", "EmitEvent", "ExecuteProcess", "GroupAction",
                       "IncludeLaunchDescription", "LogInfo", "OpaqueFunction",
                       "RegisterEventHandler", "SetEnvironmentVariable", "Shutdown",
                       "TimerAction"},
    "launch.conditions": {"IfCondition", "UnlessCondition"},
    "launch.event_handlers": {"OnProcessExit", "OnProcessStart", "OnShutdown"},
    "launch.events": {"Shutdown"},
    "launch.substitutions": {"LaunchConfiguration", "PythonExpression", "TextSubstitution"},
    "launch_ros.actions": {"Node"},
    "launch_ros.parameter_descriptions": {"ParameterValue"},
}

# launch argument -> the scripts/run option it mirrors
RUN_OPTION = {"scenario": "--scenario", "mode": "--mode", "rate": "--rate",
              "discretization": "--discretization", "law": "--law", "duration": "--duration",
              "out": "--out", "record": "--no-record", "domain_id": "--domain-id",
              "sensors": "--sensors", "controller_rate": "--controller-rate"}
# scripts/run options that only concern the launcher itself (run.csv, its own supervision)
LAUNCHER_ONLY = {"--log-rate", "--timeout", "--from-source", "--csv-from", "--quiet",
                 "--strict", "--no-preflight"}


# --------------------------------------------------------------------------- stand-ins
class Recorded:
    """A stand-in of a launch class: keeps its constructor arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs

    def __repr__(self):
        return f"{type(self).__name__}({self.args}, {self.kwargs})"


class _LaunchConfiguration(Recorded):
    def perform(self, context):
        return context.launch_configurations[self.args[0]]


def _stub_modules() -> dict:
    mods = {}
    for modname, names in API.items():
        mod = types.ModuleType(modname)
        for name in names:
            base = _LaunchConfiguration if name == "LaunchConfiguration" else Recorded
            setattr(mod, name, type(name, (base,), {"__module__": modname}))
        mods[modname] = mod
    mods["launch_ros"] = types.ModuleType("launch_ros")
    return mods


@pytest.fixture
def launch_module(monkeypatch):
    for name, mod in _stub_modules().items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("flexarm_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _declared(ld) -> dict:
    (entities,) = ld.args
    return {a.args[0]: a for a in entities if type(a).__name__ == "DeclareLaunchArgument"}


def expand(module, tmp_path, **given) -> list:
    """The actions of the launch description for the arguments ``given`` (defaults otherwise),
    as `ros2 launch` would get them from its OpaqueFunction."""
    ld = module.generate_launch_description()
    config = {n: a.kwargs["default_value"] for n, a in _declared(ld).items()}
    config["out"] = str(tmp_path / "run")
    config.update({k: str(v) for k, v in given.items()})
    for name, arg in _declared(ld).items():
        choices = arg.kwargs.get("choices")
        assert choices is None or config[name] in choices, (name, config[name])
    (entities,) = ld.args
    (opaque,) = [e for e in entities if type(e).__name__ == "OpaqueFunction"]
    context = types.SimpleNamespace(launch_configurations=config)
    return opaque.kwargs["function"](context)


def nodes(actions) -> dict:
    return {a.kwargs["executable"]: a for a in actions if type(a).__name__ == "Node"}


# --------------------------------------------------------------------------- tests
def test_imports_only_the_launch_api():
    tree = ast.parse(LAUNCH_FILE.read_text())
    used = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module.split(".")[0] in ("launch",
                                                                               "launch_ros"):
            used.setdefault(node.module, set()).update(a.name for a in node.names)
    assert used, "no launch import"
    for mod, names in used.items():
        assert mod in API and names <= API[mod], (mod, names - API.get(mod, set()))


def test_arguments_are_those_of_scripts_run(launch_module):
    declared = _declared(launch_module.generate_launch_description())
    assert set(declared) == set(RUN_OPTION)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        launcher.main(["--help"])
    # the option column of argparse's help: lines that start with two spaces and the option
    run_options = set(re.findall(r"^  (--[a-z][a-z-]*)", out.getvalue(), re.M))
    assert set(RUN_OPTION.values()) <= run_options
    assert run_options - set(RUN_OPTION.values()) == LAUNCHER_ONLY    # each one decided
    assert declared["mode"].kwargs["default_value"] == "lockstep"    # as scripts/run
    assert declared["record"].kwargs["default_value"] == "false"     # only when asked
    assert set(declared["mode"].kwargs["choices"]) == set(contract.MODES)


def test_default_launch_runs_plant_and_controller_and_shuts_down_with_the_plant(
        launch_module, tmp_path):
    actions = expand(launch_module, tmp_path)
    n = nodes(actions)
    assert set(n) == {"plant_node", "controller_node"}                 # no recorder
    assert n["plant_node"].kwargs["package"] == "flexarm_plant"
    assert n["controller_node"].kwargs["package"] == "flexarm_controller"
    handlers = [a.args[0] for a in actions if type(a).__name__ == "RegisterEventHandler"]
    exits = [h for h in handlers if type(h).__name__ == "OnProcessExit"]
    assert len(exits) == 1 and exits[0].kwargs["target_action"] is n["plant_node"]
    assert any(type(a).__name__ == "Shutdown" for a in exits[0].kwargs["on_exit"])
    assert not any(type(a).__name__ == "SetEnvironmentVariable" for a in actions)
    params = yaml.safe_load((tmp_path / "run" / "params.yaml").read_text())
    assert params["flexarm_plant"]["ros__parameters"]["min_subscribers"] == 1


def test_arguments_reach_the_nodes_as_with_scripts_run(launch_module, tmp_path):
    given = dict(scenario="paper-3.1-constant", mode="realtime", rate="500",
                 discretization="sampled", law="3.2", duration="0.5", record="true",
                 domain_id="42")
    actions = expand(launch_module, tmp_path, **given)
    out = tmp_path / "run"
    n = nodes(actions)
    assert set(n) == {"plant_node", "controller_node", "recorder_node"}
    rec = n["recorder_node"].kwargs["arguments"]
    assert rec == ["-o", str(out / "run.mcap"), "--scenario", str(out / "scenario.yaml")]
    # recorded scenario = the resolved one, overrides applied
    scen = load_scenario(str(out / "scenario.yaml"))
    assert (scen.controller.rate_hz, scen.controller.law, scen.controller.discretization,
            scen.duration) == (500.0, "3.2", "sampled", 0.5)
    env = [a.args for a in actions if type(a).__name__ == "SetEnvironmentVariable"]
    assert env == [("ROS_DOMAIN_ID", "42")]
    # both nodes get the params file; its contents are scripts/run's for the same options
    params_file = out / "params.yaml"
    for node in ("plant_node", "controller_node"):
        assert n[node].kwargs["parameters"] == [str(params_file)]
    got = yaml.safe_load(params_file.read_text())
    ref_file = tmp_path / "ref.yaml"
    launcher.write_params(ref_file, load_scenario("paper-3.1-constant").with_overrides(
        rate_hz=500.0, discretization="sampled", law="3.2", duration=0.5), "realtime",
        {"min_subscribers": 2})                               # controller + recorder
    assert got == yaml.safe_load(ref_file.read_text())
    assert got["flexarm_controller"]["ros__parameters"]["law"] == "3.2"   # a string, not 3.2
    # every parameter handed to a node is one that node declares
    for node, key in (("flexarm_plant", "plant"), ("flexarm_controller", "controller")):
        known = {p.name for p in contract.parameters_of(key)}
        assert set(got[node]["ros__parameters"]) <= known


def test_sensors_put_the_estimator_between_plant_and_controller(launch_module, tmp_path):
    actions = expand(launch_module, tmp_path, scenario="paper-3.2-sine", rate="1000",
                     discretization="sampled", sensors="ideal")
    n = nodes(actions)
    assert set(n) == {"plant_node", "controller_node", "estimator_node"}
    assert n["estimator_node"].kwargs["package"] == "flexarm_controller"
    # what scripts/run does: the controller reads the estimator's states
    assert dict(n["controller_node"].kwargs["remappings"]) == {
        contract.JOINT_STATES: "flexarm/estimate/joint_states",
        contract.ELASTIC_STATES: "flexarm/estimate/elastic_states"}
    got = yaml.safe_load((tmp_path / "run" / "params.yaml").read_text())
    ref_file = tmp_path / "ref.yaml"
    launcher.write_params(ref_file, load_scenario("paper-3.2-sine").with_overrides(
        rate_hz=1000.0, discretization="sampled"), "lockstep", {"min_subscribers": 1}, "ideal")
    assert got == yaml.safe_load(ref_file.read_text())


def _rates(tmp_path) -> tuple[float, float]:
    """(plant rate, controller rate) of the params.yaml the launch wrote."""
    got = yaml.safe_load((tmp_path / "run" / "params.yaml").read_text())
    return (got["flexarm_plant"]["ros__parameters"]["rate"],
            got["flexarm_controller"]["ros__parameters"]["rate"])


@pytest.mark.parametrize("given, rates", [
    # real time at 1 kHz without controller_rate: scripts/run's default, the controller at
    # 500 Hz (a 1 kHz Python controller and plant use up 2 cores), the plant keeps 1 kHz
    ({"mode": "realtime", "rate": "1000"}, (1000.0, 500.0)),
    ({"mode": "realtime", "rate": "1000", "controller_rate": "100"}, (1000.0, 100.0)),
    ({"mode": "realtime", "rate": "250"}, (250.0, 250.0)),        # slow enough: single-rate
    ({"mode": "lockstep", "rate": "1000"}, (1000.0, 1000.0)),      # lock-step: single-rate
    ({"mode": "lockstep", "rate": "1000", "controller_rate": "1000"}, (1000.0, 1000.0)),
])
def test_controller_rate_reaches_the_controller_as_with_scripts_run(launch_module, tmp_path,
                                                                    given, rates):
    expand(launch_module, tmp_path, scenario="paper-3.2-sine", discretization="sampled",
           **given)
    assert _rates(tmp_path) == rates
    got = yaml.safe_load((tmp_path / "run" / "params.yaml").read_text())
    ref_file = tmp_path / "ref.yaml"
    launcher.write_params(ref_file, load_scenario("paper-3.2-sine").with_overrides(
        rate_hz=float(given["rate"]), discretization="sampled"), given["mode"],
        {"min_subscribers": 1}, None,
        launcher.controller_rate_for(given["mode"], float(given["rate"]),
                                     float(given["controller_rate"])
                                     if "controller_rate" in given else None))
    assert got == yaml.safe_load(ref_file.read_text())


@pytest.mark.parametrize("given, why", [
    ({"rate": "fast"}, "rate:='fast'"),
    ({"mode": "realtime", "rate": "1000", "controller_rate": "300"},
     "controller_rate:='300': must be a whole number of rate periods"),
    ({"mode": "realtime", "rate": "250", "controller_rate": "500"},
     "controller_rate:='500'.*at most rate 250"),
    ({"mode": "lockstep", "rate": "1000", "controller_rate": "500"},
     "controller_rate:='500'.*only in real time"),
    ({"mode": "realtime", "controller_rate": "slow"}, "controller_rate:='slow'"),
    ({"duration": "-1"}, "duration"),
    ({"domain_id": "300"}, "domain_id"),
    ({"scenario": "no-such-scenario"}, "no-such-scenario"),
    ({"sensors": "no-such-sensors"}, "no-such-sensors"),
])
def test_bad_arguments_refused_before_any_node(launch_module, tmp_path, given, why):
    with pytest.raises(Exception, match=why):
        expand(launch_module, tmp_path, **given)
