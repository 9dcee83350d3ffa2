"""scripts/soak's controller rate and its reference run (issue 8): the controller's default
rate under a fast driver, and the multi-rate reference, the same loop offline without latency,
whose error grows with the controller's period (its sampled law at its own period)."""
import pytest

from flexarm_msgs_cfg.contract import period_ns
from flexarm_tools.ops import launcher, soak
from flexarm_tools.ops.soak import CONTROLLER_RATE_MAX, default_controller_rate, \
    lockstep_theta_error_rms

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("rate", [100.0, 250.0, 500.0, 800.0, 1000.0, 2000.0, 10000.0])
def test_default_controller_rate_divides_the_driver_rate(rate):
    c = default_controller_rate(rate)
    assert c <= min(rate, CONTROLLER_RATE_MAX)
    assert period_ns(c) % period_ns(rate) == 0          # a whole number of driver ticks
    assert c == rate or c > CONTROLLER_RATE_MAX / 2     # the highest such rate


def test_run_and_soak_share_the_controller_rate_default_and_check():
    """scripts/run uses the soak's default and check: the same functions, not copies."""
    assert soak.default_controller_rate is launcher.default_controller_rate
    assert soak.controller_rate_error is launcher.controller_rate_error
    assert soak.CONTROLLER_RATE_MAX == launcher.CONTROLLER_RATE_MAX


@pytest.mark.parametrize("mode, rate, requested, expected", [
    ("realtime", 1000.0, None, 500.0),       # a newcomer's 1 kHz run: the default, multi-rate
    ("realtime", 250.0, None, 250.0),        # at or below the bound: single-rate
    ("realtime", 1000.0, 100.0, 100.0),      # asked for
    ("lockstep", 1000.0, None, 1000.0),      # lock-step: the driver's rate
    ("lockstep", 10000.0, None, 10000.0),
])
def test_controller_rate_of_a_run(mode, rate, requested, expected):
    assert launcher.controller_rate_for(mode, rate, requested) == expected


def test_the_direct_law_keeps_its_rate_by_default():
    """The default multi-rate is for the sampled law: the direct law needs its high rate (SPEC
    7: at [-45, 0] deg unstable at 1 kHz, spectral radius 11.7), so a 10 kHz real-time run
    stays single-rate unless a controller rate is asked for."""
    assert launcher.controller_rate_for("realtime", 10000.0, None, "direct") == 10000.0
    assert launcher.controller_rate_for("realtime", 10000.0, None, "sampled") == 500.0
    assert launcher.controller_rate_for("realtime", 10000.0, 5000.0, "direct") == 5000.0


@pytest.mark.parametrize("controller_rate, rate, mode, words", [
    (500.0, 1000.0, "realtime", None),
    (100.0, 1000.0, "realtime", None),
    (1000.0, 1000.0, "lockstep", None),      # single-rate lock-step
    (300.0, 1000.0, "realtime", "whole number of --rate periods"),   # 3.33 driver periods
    (500.0, 250.0, "realtime", "at most --rate 250 Hz"),             # faster than the driver
    (float("nan"), 1000.0, "realtime", "whole number"),
    (float("inf"), 1000.0, "realtime", "whole number"),
    (0.0, 1000.0, "realtime", "whole number"),
    (0.5, 1000.0, "realtime", "at least 1 Hz"),     # the nodes' rate range (RATE_MIN)
    (500.0, 1000.0, "lockstep", "only in real time"),
])
def test_controller_rate_check(controller_rate, rate, mode, words):
    why = launcher.controller_rate_error(controller_rate, rate, mode)
    if words is None:
        assert why is None
    else:
        assert why is not None and words in why, why
        # one rule per message: a divisor refusal does not read as the upper bound's
        if words.startswith("whole number of"):
            assert "at most" not in why, why
        if words.startswith("at most"):
            assert "whole number" not in why, why


@pytest.mark.parametrize("rate", [100.0, 250.0, 1000.0, 2000.0, 10000.0, 4000.0, 1250.0])
def test_the_default_passes_the_check(rate):
    assert launcher.controller_rate_error(default_controller_rate(rate), rate) is None


def test_multirate_reference_lies_between_the_rates():
    """1 kHz driver, 3 s of paper-3.2-sine (warm-up 1 s): the loop with the controller at
    500 Hz tracks worse than the single-rate 1 kHz lock-step and better than at 250 Hz."""
    args = ("paper-3.2-sine", 1000.0, "sampled", 3.0, 1.0)
    single = lockstep_theta_error_rms(*args)
    at500 = lockstep_theta_error_rms(*args, None, 500.0, "feedback")
    at250 = lockstep_theta_error_rms(*args, None, 250.0, "feedback")
    assert single < at500 < at250
    # the driver at the controller's own rate: the reference is the single-rate lock-step
    assert lockstep_theta_error_rms(*args, None, 1000.0, "feedback") == single
