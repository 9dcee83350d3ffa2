"""The pre-flight stability check against the sampling findings of SPEC section 7 (measured there
with an independent implementation)."""
from dataclasses import replace

import pytest

import math

from flexarm_msgs_cfg.scenario import TrajectorySpec, load_scenario
from flexarm_tools.sim import preflight


def _constant(theta_d_deg, rate, discretization="direct"):
    s = load_scenario("paper-3.1-constant").with_overrides(rate_hz=rate,
                                                           discretization=discretization)
    return replace(s, trajectory=TrajectorySpec(kind="constant", theta_d=tuple(
        math.radians(v) for v in theta_d_deg)))


@pytest.mark.parametrize("theta_d,rho", [((-45, 0), 0.99996), ((-45, 45), 8.9), ((0, 30), 4.7)])
def test_direct_law_at_10kHz_depends_on_the_configuration(theta_d, rho):
    """SPEC 7: spectral radius at the end equilibrium 0.99996 at [-45, 0] deg, 8.9 at [-45, 45],
    4.7 at [0, 30] (the limit moves with lambda_min(H))."""
    v = preflight.check(_constant(theta_d, 10000.0), advise=False)
    end = v.points[-1]
    assert "end equilibrium" in end.label
    assert end.rho == pytest.approx(rho, rel=2e-2 if rho > 1 else 1e-4)
    assert v.stable == (rho < 1)


def test_direct_law_at_1kHz_diverges_and_the_advice_is_checked():
    """SPEC 7: 11.7 at 1 ms; stable only above ~7.3 kHz; the sampled form is stable at 1 kHz."""
    v = preflight.check(_constant((-45, 0), 1000.0))
    assert not v.stable and v.points[0].rho == pytest.approx(11.7, rel=1e-2)
    assert v.stable_rate_hz is not None and 7300 < v.stable_rate_hz <= 10000
    assert v.other_discretization_stable
    # the advice is itself a stable configuration, and the rate below it is not: neither the
    # candidate below it nor a rate 10 % lower (with a whole number of ns per sample)
    assert preflight.check(_constant((-45, 0), v.stable_rate_hz), advise=False).stable
    below = max(r for r in preflight.CANDIDATE_RATES if r < v.stable_rate_hz)
    lower = 1e9 / math.ceil(1e9 / (0.9 * v.stable_rate_hz))
    for rate in (below, lower):
        assert not preflight.check(_constant((-45, 0), rate), advise=False).stable, rate
    assert "UNSTABLE" in v.message() and f"{v.stable_rate_hz:g} Hz" in v.message()


def test_sampled_law_takes_one_period_of_command_delay_not_two():
    """The project's finding (tests/unit/test_controller.py, nonlinear runs): the 1 kHz sampled
    law survives one period of command delay and runs away with two."""
    s = load_scenario("paper-3.2-sine").with_overrides(rate_hz=1000.0, discretization="sampled")
    assert preflight.check(s, 0, advise=False).stable
    assert preflight.check(s, 1, advise=False).stable
    assert not preflight.check(s, 2, advise=False).stable


def test_the_controller_checks_over_its_own_model_without_the_plant():
    """flexarm_controller.preflight with the controller's model as the arm (what the
    controller node runs) finds the same limits as the check over the simulated plant."""
    from flexarm_controller import preflight as own
    v = own.check(_constant((-45, 45), 10000.0), advise=False)
    assert v.points[-1].rho == pytest.approx(8.9, rel=2e-2) and not v.stable
    assert own.check(_constant((-45, 0), 10000.0), advise=False).stable


def test_a_multi_rate_run_is_judged_at_the_controllers_rate(capsys):
    """A controller slower than the driver runs its sampled law at its own period (issue 8), so
    the command-line check judges that rate: the direct law at [-45, 0] deg is stable with a
    10 kHz driver and controller (SPEC 7: 0.99996), unstable with the controller at 1 kHz
    (11.7), whatever the driver's rate."""
    from types import SimpleNamespace
    args = SimpleNamespace(strict=True, quiet=True, no_preflight=False)
    s = _constant((-45, 0), 10000.0)
    assert preflight.run_check(s, args, "run") is None
    assert preflight.run_check(s, args, "run", controller_rate_hz=10000.0) is None
    assert preflight.run_check(s, args, "run", controller_rate_hz=1000.0) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("run: ERROR:") and "1000 Hz" in line


def _through_the_path(scenario, path, duration):
    """The command-path run (the driver's own code, the nonlinear arm) of ``path``."""
    from flexarm_tools.sim.command_path import run_command_path
    return run_command_path(scenario.with_overrides(duration=duration), path)


def test_a_delay_of_a_fraction_of_a_controller_sample_is_judged_as_the_run_goes():
    """4 kHz driver, 1 kHz controller (m = 4, its plain effort held over its own period): a
    delay of 4 driver ticks is one controller period, which the 1 kHz sampled law takes; 5
    ticks (1.25 periods: the map's period then holds two torques) it does not, and the run
    through the command path runs away where the check says so."""
    from flexarm_tools.sim.command_path import CommandPath
    from flexarm_tools.sim.latency import LatencyModel
    s = load_scenario("paper-3.2-sine").with_overrides(rate_hz=4000.0, discretization="sampled")
    for ticks, stable in ((4, True), (5, False)):
        path = CommandPath(latency=LatencyModel(ticks), controller_rate_hz=1000.0)
        kw = preflight.path_model(s, path)
        assert kw["delay_periods"] == ticks and kw["controller_rate_hz"] == 1000.0
        v = preflight.check(s.with_overrides(rate_hz=1000.0), ticks, advise=False,
                            ticks_per_sample=4)
        assert v.stable == stable, (ticks, v.rho_max)
        assert f"(driver at 4000 Hz) with {ticks} driver period(s) of command delay" in (
            v.message())
        assert _through_the_path(s, path, 1.0).ran_away == (not stable), ticks


def test_answers_for_the_predicted_state_take_the_delay_the_plain_law_does_not():
    """Controller.predict over the torques in flight (scripts/simulate --predict): two periods
    of delay at 1 kHz sampled are stable with it (without: unstable, the test above), and the
    run through the command path holds its track."""
    from flexarm_tools.sim.command_path import CommandPath, theta_error_last
    from flexarm_tools.sim.latency import LatencyModel
    s = load_scenario("paper-3.2-sine").with_overrides(rate_hz=1000.0, discretization="sampled")
    assert preflight.check(s, 2, advise=False, predict=True).stable
    assert not preflight.check(s, 2, advise=False).stable
    res = _through_the_path(s, CommandPath(latency=LatencyModel(2), predict=True), 2.0)
    assert not res.ran_away and theta_error_last(res.log) < 1e-2


@pytest.mark.parametrize("delay,jitter,late,ticks", [
    (2.0, 0.0, 0.0, 2), (1.5, 0.0, 0.0, 2), (1.0, 0.5, 0.0, 2), (0.0, 0.3, 0.0, 1),
    (1.0, 0.0, 0.3, 1)])
def test_the_delay_judged_is_the_shortest_every_answer_has(delay, jitter, late, ticks):
    """A command acts from the first driver tick at or after its arrival (latency.py): a fixed
    delay d is ceil(d) ticks, a positive jitter draw makes it the tick after d; the line says
    what the map leaves out."""
    from flexarm_tools.sim.command_path import CommandPath
    from flexarm_tools.sim.latency import LatencyModel
    s = load_scenario("paper-3.2-sine")
    kw = preflight.path_model(s, CommandPath(latency=LatencyModel(delay, jitter, late)))
    assert kw["delay_periods"] == ticks
    assert ("not modelled" in kw["note"]) == bool(jitter or late)


def test_with_the_feedback_command_the_line_says_what_was_judged(capsys):
    """The driver evaluates the feedback command at every tick on its own state: judged as the
    undelayed loop at the driver's rate (the analysis: no delay up to 50 periods diverged), and
    the line names what it did not model (as the controller node's FEEDBACK_CAVEAT)."""
    from types import SimpleNamespace
    from flexarm_tools.sim.command_path import CommandPath
    from flexarm_tools.sim.latency import LatencyModel
    s = load_scenario("paper-3.2-sine").with_overrides(rate_hz=1000.0, discretization="sampled")
    kw = preflight.path_model(s, CommandPath(command="feedback", latency=LatencyModel(2),
                                             controller_rate_hz=500.0))
    assert kw.get("delay_periods", 0) == 0 and kw.get("controller_rate_hz") is None
    args = SimpleNamespace(strict=True, quiet=False, no_preflight=False)
    assert preflight.run_check(s, args, "simulate", **kw) is None
    line = capsys.readouterr().err.strip()
    assert "stable" in line and "1000 Hz" in line and "feedback command" in line
    assert "the delay (2 periods)" in line and "500 Hz" in line and "not modelled" in line


@pytest.mark.parametrize("delay,m,words", [
    (2000, 1, ["2000 ticks of command delay", "beyond the 64"]),
    (300, 4, ["300 driver ticks", "75 controller samples in flight", "beyond the 64"])])
def test_a_delay_beyond_what_the_map_models_is_not_judged(monkeypatch, capsys, delay, m, words):
    """The map's state carries the ceil(D / m) answers in flight: 2000 ticks at 10 kHz were a
    4020-value state, dense eigenvalues at 9 points, ~18 times over for an unstable verdict's
    advice (hours before the run). Beyond 64 in flight the verdict is "not judged", without
    building the map, and the command line says so in one WARNING line (even --quiet) and
    runs: --strict refuses a run judged unstable, as a check that is not possible it runs."""
    from types import SimpleNamespace
    from flexarm_controller import preflight as own

    def built(*a, **k):
        raise AssertionError("the map was built")
    monkeypatch.setattr(own, "_radii", built)
    s = load_scenario("paper-3.2-sine").with_overrides(rate_hz=10000.0, discretization="sampled")
    v = preflight.check(s, delay, ticks_per_sample=m)
    assert not v.judged and not v.stable and not v.points
    assert v.message().startswith("pre-flight: not judged: ")
    for w in words:
        assert w in v.not_judged, (w, v.not_judged)
    for strict in (True, False):
        args = SimpleNamespace(strict=strict, quiet=True, no_preflight=False)
        kw = dict(delay_periods=delay)
        if m > 1:
            kw["controller_rate_hz"] = 10000.0 / m
        assert preflight.run_check(s, args, "simulate", **kw) is None
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(
            "simulate: WARNING: pre-flight: not judged: "), lines
        assert ("--strict refuses only a run judged unstable" in lines[0]) == strict
    # at the bound the map is built (and judged)
    with pytest.raises(AssertionError, match="the map was built"):
        preflight.check(s, 64)


def test_a_delay_that_is_not_a_whole_number_of_ticks_is_refused_not_truncated():
    """check() counts the delay in driver ticks; 1.5 was int()-ed to 1, a verdict one tick short
    (the 1 kHz sampled law takes 1 tick, not 2: a stable verdict for a loop that diverges).
    The command line turns a fractional --delay-periods into the ticks it acts after
    (delay_ticks: ceil, the first tick at or after the arrival); check() refuses anything
    else, naming it, and a prediction is over a whole number of ticks only."""
    from flexarm_tools.sim.command_path import CommandPath
    from flexarm_tools.sim.latency import LatencyModel
    from flexarm_msgs_cfg.params import ParameterError
    s = load_scenario("paper-3.2-sine").with_overrides(rate_hz=1000.0, discretization="sampled")
    for name, kw in (("delay_periods", dict(delay_periods=1.5)),
                     ("delay_periods", dict(delay_periods=float("nan"))),
                     ("ticks_per_sample", dict(delay_periods=1, ticks_per_sample=2.5))):
        with pytest.raises(ValueError, match=name):
            preflight.check(s, advise=False, **kw)
    assert not preflight.check(s, 2.0, advise=False).stable          # 2.0 is 2 ticks
    ticks = preflight.path_model(s, CommandPath(latency=LatencyModel(1.5)))["delay_periods"]
    assert not preflight.check(s, ticks, advise=False).stable       # 1.5 acts after 2 ticks
    for lat in (LatencyModel(2.5), LatencyModel(2, jitter_periods=0.5),
                LatencyModel(2, late_fraction=0.1)):
        with pytest.raises(ParameterError, match="predict"):
            CommandPath(latency=lat, predict=True)
    CommandPath(latency=LatencyModel(2.0), predict=True)


@pytest.mark.parametrize("jitter,late,named,not_named", [
    (0.0, 0.3, ["the late answers", "are not modelled"], ["jitter"]),
    (0.5, 0.0, ["the jitter", "is not modelled"], ["late answers"]),
    (0.5, 0.3, ["the jitter and the late answers", "are not modelled"], [])])
def test_the_note_names_only_what_the_map_leaves_out(jitter, late, named, not_named):
    """--late-fraction alone said "the jitter and the late answers ... are not modelled" of a
    run without jitter: the note names what was given."""
    from flexarm_tools.sim.command_path import CommandPath
    from flexarm_tools.sim.latency import LatencyModel
    s = load_scenario("paper-3.2-sine")
    note = preflight.path_model(s, CommandPath(latency=LatencyModel(1.0, jitter, late)))["note"]
    for w in named:
        assert w in note, (w, note)
    for w in not_named:
        assert w not in note, (w, note)
