"""scripts/soak's controller rate and its reference run (issue 8): the controller's default
rate under a fast driver, and the multi-rate reference, the same loop offline without latency,
whose error grows with the controller's period (its sampled law at its own period)."""
import pytest

from flexarm_msgs_cfg.contract import period_ns
from flexarm_tools.ops.soak import CONTROLLER_RATE_MAX, default_controller_rate, \
    lockstep_theta_error_rms

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("rate", [100.0, 250.0, 500.0, 800.0, 1000.0, 2000.0, 10000.0])
def test_default_controller_rate_divides_the_driver_rate(rate):
    c = default_controller_rate(rate)
    assert c <= min(rate, CONTROLLER_RATE_MAX)
    assert period_ns(c) % period_ns(rate) == 0          # a whole number of driver ticks
    assert c == rate or c > CONTROLLER_RATE_MAX / 2     # the highest such rate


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
