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
    # the advice is itself a stable configuration, and the rate below it is not
    assert preflight.check(_constant((-45, 0), v.stable_rate_hz), advise=False).stable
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
