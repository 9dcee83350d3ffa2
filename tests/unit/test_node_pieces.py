"""What the node shells hand to ROS-free pieces (issue 10 item 1), without DDS: how the plant's
and the controller's parameters combine with the mode (`PlantSettings`, `ControllerSettings`),
which command topics the plant takes, how the driver and the control step are built from a
scenario, and the values of /diagnostics and the stats file. Parameters come from a made-up
``get`` over the defaults of contract.PARAMETERS, as NodeParameters gives them."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from flexarm_controller import preflight
from flexarm_controller.assembly import (PUBLISHED, REJECT_REASONS, ControllerSettings,
                                         ControlStep)
from flexarm_controller.controller import Controller
from flexarm_controller.trajectories import trajectory_from_spec
from flexarm_msgs_cfg import contract
from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_plant.sim_driver import PlantSettings, SimulatedDriver

MS = 1_000_000


def params(**given):
    """``get(name)``: the given value, else the contract's default."""
    return lambda name: given[name] if name in given else contract.default(name)


@pytest.fixture(scope="module")
def scen():
    return load_scenario("paper-3.2-sine").with_overrides(duration=0.01, rate_hz=1000.0,
                                                          discretization="sampled")


# ------------------------------------------------------------------------------ plant
def test_plant_settings_take_every_parameter_and_no_limit_for_an_empty_effort_limit():
    s = PlantSettings.from_parameters(params(effort_limit=[], hold_timeout=0.3), True)
    assert s.effort_limit == (math.inf, math.inf) and s.hold_timeout == 0.3
    assert s.state_timeout == contract.default("state_timeout")
    s = PlantSettings.from_parameters(params(effort_limit=[20.0, 5.0]), True)
    assert s.effort_limit == (20.0, 5.0)
    with pytest.raises(AttributeError):
        s.accept = "effort"                     # frozen: read once at start-up


def test_plant_settings_refuse_what_the_mode_cannot_do():
    # lock-step needs a reader of the states, real time may run without one
    assert PlantSettings.from_parameters(params(min_subscribers=0), True).min_subscribers == 0
    with pytest.raises(ParameterError, match="min_subscribers = 0: must be >= 1"):
        PlantSettings.from_parameters(params(min_subscribers=0), False)
    # lock-step needs a stamped answer: the unstamped array alone, efforts only, is refused
    bad = params(command_input="effort_controller", accept="effort")
    with pytest.raises(ParameterError, match="command_input = 'effort_controller'"):
        PlantSettings.from_parameters(bad, False)
    assert PlantSettings.from_parameters(bad, True).accept == "effort"
    ok = params(command_input="effort_controller", accept="both")
    assert PlantSettings.from_parameters(ok, False).command_input == "effort_controller"


@pytest.mark.parametrize("command_input", contract.COMMAND_INPUTS)
@pytest.mark.parametrize("accept", ("effort", "feedback", "both"))
def test_the_plant_takes_the_command_topics_of_its_input_and_kinds(command_input, accept):
    """The rule of docs/nodes.md: the feedback command with accept feedback or both, from any
    input; the efforts only with accept effort or both, on the input's topics."""
    s = PlantSettings.from_parameters(params(command_input=command_input, accept=accept), True)
    got = dict(s.command_topics())
    want = set()
    if accept in ("feedback", "both"):
        want.add("feedback_command")
    if accept in ("effort", "both"):
        if command_input in ("effort_command", "both"):
            want.add("effort_command")
        if command_input in ("effort_controller", "both"):
            want.add("effort_controller_commands")
    assert set(got) == want
    assert all(got[k] == contract.TOPICS[k].name for k in got)


def test_driver_from_scenario_samples_the_duration_and_is_created_at_the_clock(scen):
    s = PlantSettings.from_parameters(params(command_timeout=0.02, max_lag=0.005,
                                             start_active=False, accept="feedback"), True)
    sim = SimulatedDriver.from_scenario(scen, s, True, clock=lambda: 1234)
    assert sim.dt_ns == MS and sim.nsteps == 11          # t = 0, 1 ms, ..., 10 ms
    np.testing.assert_array_equal(sim.x, scen.x0)
    assert sim.input.created_ns == 1234 and not sim.input.active
    assert sim.input.guard.command_timeout_ns == 20 * MS and sim.ticks.max_lag_ns == 5 * MS
    assert sim.driver.accept == "feedback" and sim.realtime
    assert sim.driver.hold_timeout_ns == round(s.hold_timeout * 1e9)


def test_plant_diagnostics_and_stats(scen):
    s = PlantSettings.from_parameters(params(effort_limit=[]), False)
    sim = SimulatedDriver.from_scenario(scen, s, False)
    config = sim.config_values(s, scen.name, 1000.0)
    assert config["mode"] == "lockstep" and config["samples"] == 11
    assert config["effort_limit"] == [math.inf, math.inf]
    assert config["hold_timeout_s"] == s.hold_timeout and config["accept"] == s.accept
    assert config["clock_horizon_s"] == pytest.approx(sim.driver.clock_horizon_ns * 1e-9)
    sim.published, sim.republished = 7, 2
    rates = {"state_rate_hz": 1.0, "command_rate_hz": 2.0}
    lv, msg, vals = sim.diagnostics(config, rates, s)
    assert (lv, msg) == (0, "running")
    assert vals["published_states"] == 7 and vals["republished_states"] == 2
    assert vals["state_rate_hz"] == 1.0 and vals["sample"] == 0
    assert list(vals)[:len(config)] == list(config)     # the fixed values first, as before
    # a message replaces the status only at a level at least the status's; an error wins
    assert sim.diagnostics(config, rates, s, 1, "waiting for a command")[:2] == \
        (1, "waiting for a command")
    assert sim.diagnostics(config, rates, s, None, "starting")[:2] == (0, "starting")
    sim.error = "plant stopped"
    assert sim.diagnostics(config, rates, s, 1, "waiting")[:2] == (2, "plant stopped")
    assert sim.diagnostics(config, rates, s, 2, "run complete")[:2] == (2, "run complete")
    unrun = sim.unrun_stats(scen.name)
    assert unrun["mode"] == "lockstep" and unrun["samples"] == 0 and not unrun["completed"]
    assert unrun["error"] == "plant stopped" and unrun["published_states"] == 7
    sim.k = sim.nsteps
    done = sim.final_stats(1.0, scen.name, 1000.0)
    assert done["completed"] and done["samples"] == 11 and done["rate_hz"] == 1000.0
    assert done["scenario"] == scen.name and done["accepted_commands"] == 0


# ------------------------------------------------------------------------------ controller
def test_controller_settings_by_mode():
    p = params(predict_periods=3, feedback_command=True)
    rt, ls = (ControllerSettings.from_parameters(p, m) for m in (True, False))
    assert rt.predict_periods == 3 and not rt.feedback      # a prediction: no feedback command
    assert ls.predict_periods == 0 and ls.feedback          # lock-step: no prediction
    s = ControllerSettings.from_parameters(params(feedback_command=False), True)
    assert not s.feedback and s.feedback is False
    assert REJECT_REASONS == ("malformed", "names", "length", "future")
    assert PUBLISHED[0] == "feedback_command"               # left out without feedback


@pytest.mark.parametrize("realtime", (True, False))
def test_control_step_from_settings(scen, realtime):
    model = scen.plant_model()
    ctrl = Controller(scen.controller_model(model), scen.controller,
                      trajectory_from_spec(scen.trajectory))
    s = ControllerSettings.from_parameters(params(resume_samples=5, start_active=False,
                                                  ramp_time=0.1, stale_periods=4), realtime)
    step = ControlStep.from_settings(ctrl, scen, model, s)
    sup = step.supervisor
    assert step.lockstep is (not realtime) and step.assembler.lockstep is (not realtime)
    assert step.period_ns == MS and step.ramp_time_ns == 100 * MS
    assert sup.resume_samples == (5 if realtime else 1) and sup.stale_periods == 4
    assert sup.delta_bound == model.delta_bound             # 0: the model's
    # the supervisor guards H(q) of the controller's model: lambda_min(H) at delta = 0 > 0
    cm = ctrl.model
    assert sup.model is cm and sup.h_min > 0
    assert sup.lambda_ref == pytest.approx(min(np.linalg.eigvalsh(cm.A0 + c * cm.A1)[0]
                                               for c in (-1.0, 1.0))) and sup.lambda_ref > 0
    assert not sup.active                                   # start_active false
    assert step.feedback == s.feedback and ctrl.t_origin == 0.0
    config = s.config_values(scen, "realtime" if realtime else "lockstep", sup)
    assert config["resume_samples"] == sup.resume_samples and config["ramp_time_s"] == 0.1
    assert config["feedback_command"] is s.feedback and config["rate_hz"] == 1000.0


def _verdict(stable):
    return SimpleNamespace(stable=stable, message=lambda: "VERDICT")


@pytest.mark.parametrize("how, stable, expect", [
    ("warn", True, ("info", "VERDICT")), ("strict", True, ("info", "VERDICT")),
    ("warn", False, ("warning", "VERDICT")), ("strict", False, ParameterError)])
def test_preflight_verdict_of_the_node(monkeypatch, scen, how, stable, expect):
    monkeypatch.setattr(preflight, "check", lambda sc: _verdict(stable))
    if expect is ParameterError:
        with pytest.raises(ParameterError, match="preflight = 'strict': VERDICT"):
            preflight.node_verdict(scen, how)
    else:
        assert preflight.node_verdict(scen, how) == expect


def test_preflight_of_a_feedback_command_node_says_what_it_judged(monkeypatch, scen):
    """The node's map is plain effort held over its own period; with the feedback command the
    driver closes the loop at its own rate (a 100 Hz controller under a 1 kHz driver is stable,
    docs/nodes.md): an unstable line says so, a stable one is unchanged."""
    monkeypatch.setattr(preflight, "check", lambda sc: _verdict(False))
    level, line = preflight.node_verdict(scen, "warn", feedback=True)
    assert level == "warning" and line.startswith("VERDICT; judged as plain effort")
    assert "feedback_command" in line
    assert preflight.node_verdict(scen, "warn", feedback=False) == ("warning", "VERDICT")
    monkeypatch.setattr(preflight, "check", lambda sc: _verdict(True))
    assert preflight.node_verdict(scen, "warn", feedback=True) == ("info", "VERDICT")


def test_preflight_off_checks_nothing(monkeypatch, scen):
    monkeypatch.setattr(preflight, "check", lambda sc: pytest.fail("checked"))
    assert preflight.node_verdict(scen, "off") is None
