"""Errors by kind (issue 10 item 4c): `FeedbackCommand.check` names what is wrong with a
`contract.Rejection` (a `contract.Reject` kind + the detail), and the counters of the driver
(`DriverTick`), the plant's guard (`CommandGuard` / `PlantInput`) and the codec (`CdrError`)
count those same kinds; no caller recovers a kind from a message text. No DDS."""
from __future__ import annotations

import numpy as np
import pytest

from flexarm_msgs_cfg import cdr
from flexarm_msgs_cfg.contract import Reject, Rejection
from flexarm_msgs_cfg.feedback import N_STATE, FeedbackCommand
from flexarm_plant import command_guard, driver
from flexarm_plant.command_guard import CommandGuard, PlantInput
from flexarm_plant.driver import DriverTick

# (a K of 1e308s overflows in check's sum: that is the case, the warning is expected)
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")

MS = 1_000_000
JOINTS = ("joint1", "joint2")


def good(stamp_ns=5 * MS) -> FeedbackCommand:
    return FeedbackCommand.from_arrays(stamp_ns, [1.0, -2.0], np.linspace(-1, 1, N_STATE),
                                       np.full((2, N_STATE), 0.1), [0.5, -0.25])


def bad(change: str) -> FeedbackCommand:
    """A command with one thing wrong (``change``: which)."""
    c = good()
    if change == "tau0 length":
        c.tau0 = np.zeros(3)
    elif change == "K shape":
        c.K = np.zeros(2 * N_STATE)                 # the flat wire form, not reshaped
    elif change == "x0 not an array":
        c.x0 = list(c.x0)
    elif change == "tau_t nan":
        c.tau_t[1] = np.nan
    elif change == "K inf":
        c.K[0, 3] = np.inf
    elif change == "K overflowing":
        c.K[:] = 1e308                             # finite values whose sum is not
    elif change == "stamp negative":
        c.stamp_ns = -1
    elif change == "stamp float":
        c.stamp_ns = 1.5e6
    return c


# (change, kind, the array or field the detail names)
CASES = [("tau0 length", Reject.LENGTH, "tau0"), ("K shape", Reject.LENGTH, "K"),
         ("x0 not an array", Reject.LENGTH, "x0"), ("tau_t nan", Reject.NONFINITE, "tau_t"),
         ("K inf", Reject.NONFINITE, "K"), ("K overflowing", Reject.NONFINITE, "K"),
         ("stamp negative", Reject.STAMP, "stamp_ns"), ("stamp float", Reject.STAMP, "stamp_ns")]


def test_a_well_formed_command_has_no_rejection():
    assert good().check() is None
    assert good(0).check() is None                   # stamp 0: the first lock-step sample


@pytest.mark.parametrize("change, kind, name", CASES)
def test_check_names_the_kind_and_the_field(change, kind, name):
    r = bad(change).check()
    assert isinstance(r, Rejection) and r.reason is kind
    assert r.detail.startswith(f"{name} ") or r.detail.startswith(f"{name} =")
    assert str(r) == f"{kind.value}: {r.detail}"     # the log line's "kind: detail"


def test_shape_comes_before_finiteness_and_the_stamp():
    c = bad("tau_t nan")
    c.stamp_ns = -1
    assert c.check().reason is Reject.NONFINITE
    c.x0 = np.zeros(N_STATE + 1)
    assert c.check().reason is Reject.LENGTH


def test_rejection_is_a_frozen_value():
    r = Rejection(Reject.STALE, "too old")
    assert r == Rejection(Reject.STALE, "too old") and hash(r) == hash(Rejection("stale",
                                                                                 "too old"))
    with pytest.raises(AttributeError):
        r.detail = "other"


@pytest.mark.parametrize("change, kind, name", CASES)
def test_the_driver_counts_each_kind_of_the_check(change, kind, name):
    d = DriverTick((20.0, 20.0))
    ok, why = d.offer_feedback(bad(change), 0)
    assert not ok and why is d.last_rejection and why == bad(change).check()
    assert why.reason is kind and str(why) == str(bad(change).check())
    assert {k: v for k, v in d.rejected.items() if v} == {kind.value: 1}
    counters = d.counters()
    assert counters[f"driver_rejected_{kind.value}"] == 1


@pytest.mark.parametrize("change, kind, name", CASES)
def test_the_guard_counts_the_kind_or_malformed(change, kind, name):
    """The guard has no ``stamp`` counter: a bad stamp is a malformed command there (as before
    the kinds were typed); the other kinds are counted under their own name."""
    g = CommandGuard(JOINTS, (20.0, 20.0), 10 * MS)
    inp = PlantInput(g, DriverTick((20.0, 20.0)), lockstep=False)
    ok, why = inp.take_feedback(bad(change), 1 * MS)
    counted = kind if kind.value in command_guard.REASONS else Reject.MALFORMED
    assert not ok and g.last_rejection.reason is counted
    assert why is g.last_rejection
    assert str(why) == f"{counted.value}: {bad(change).check().detail}"
    assert {k: v for k, v in g.rejected.items() if v} == {counted.value: 1}
    assert g.counters()[f"rejected_{counted.value}"] == 1
    assert g.counters()["last_rejection"] == str(why)


def test_a_message_the_codec_refuses_is_counted_by_its_kind():
    g = CommandGuard(JOINTS, (20.0, 20.0), 10 * MS)
    inp = PlantInput(g, DriverTick((20.0, 20.0)), lockstep=False)
    for data, kind in ((b"\x00\x01\x00\x00garbage", Reject.MALFORMED),
                       (cdr.encode_joint_state(MS, ("joint1", "joint1"), [], [], [0.0, 0.0]),
                        Reject.NAMES)):
        ok, why, _ = inp.take_message("effort_command", data, 2 * MS)
        assert not ok and g.last_rejection.reason is kind
        assert str(why).startswith(f"{kind.value}: ")
        assert g.rejected[kind.value] == 1


@pytest.mark.parametrize("accept, offer, kind, line", [
    ("feedback", ([1.0, 2.0], 0, 0), Reject.KIND,
     "kind: effort commands are not accepted (accept = feedback)"),
    ("both", ([1.0, 2.0, 3.0], 0, 0), Reject.LENGTH, "length: 3 efforts for 2 joints"),
    ("both", ([1.0, float("inf")], 0, 0), Reject.NONFINITE, "nonfinite: effort = [1.0, inf]"),
    ("both", ([1.0, 2.0], 0, 1 * MS), Reject.STALE,
     "stale: stamp 1000000 ns older than the newest 2000000 ns")])
def test_the_driver_rejects_an_effort_with_a_rejection_of_its_kind(accept, offer, kind, line):
    """DriverTick.offer_effort: (False, the Rejection) counted once under driver_rejected_<kind>
    and kept as last_rejection, its text the log line; an accepted offer: (True, None)."""
    d = DriverTick((20.0, 20.0), accept=accept)
    if kind is Reject.STALE:
        assert d.offer_effort([0.5, 0.5], 0, 2 * MS) == (True, None)
    ok, why = d.offer_effort(*offer)
    assert ok is False and isinstance(why, Rejection) and why is d.last_rejection
    assert why.reason is kind and str(why) == line
    assert {k: v for k, v in d.rejected.items() if v} == {kind.value: 1}
    assert d.counters()[f"driver_rejected_{kind.value}"] == 1
    assert d.offer_feedback(good(3 * MS), 0) == ((False, d.last_rejection) if accept == "effort"
                                                 else (True, None))
    assert d.last_rejection is why                      # an accepted offer keeps the last one


def test_the_driver_rejects_a_feedback_command_it_does_not_take():
    d = DriverTick((20.0, 20.0), accept="effort")
    ok, why = d.offer_feedback(good(), 0)
    assert (ok, why) == (False, Rejection(Reject.KIND, "feedback commands are not accepted "
                                                       "(accept = effort)"))
    assert why is d.last_rejection and d.rejected["kind"] == 1


def test_counter_keys_are_the_kinds_strings():
    """/diagnostics keys and the stats JSON are built from these: plain strings, each a kind."""
    for reasons in (driver.REJECT_REASONS, command_guard.REASONS):
        assert all(type(r) is str and Reject(r).value == r for r in reasons)
    assert driver.REJECT_REASONS == ("kind", "length", "nonfinite", "stale", "stamp")
    assert command_guard.REASONS == ("nonfinite", "length", "names", "stale", "malformed", "kind")
    assert {cdr.CdrError.reason, cdr.NamesError.reason, cdr.LengthError.reason} == \
        {Reject.MALFORMED, Reject.NAMES, Reject.LENGTH}


# ------------------------------------------------------------------- the intake's rejections
def effort_command(stamp_ns, effort, names=JOINTS) -> bytes:
    return cdr.encode_joint_state(stamp_ns, names, effort=effort)


def realtime_intake(accept="both") -> PlantInput:
    """A real-time intake that has accepted a command answering 5 ms."""
    inp = PlantInput(CommandGuard(JOINTS, (20.0, 20.0), 10 * MS),
                     DriverTick((20.0, 20.0), accept=accept), lockstep=False)
    if accept != "feedback":
        assert inp.take_message("effort_command", effort_command(5 * MS, [1.0, 2.0]), 5 * MS)[0]
    return inp


INTAKE_CASES = [   # (topic, message, accept, kind, detail: the log line after "kind: ")
    ("effort_command", effort_command(6 * MS, [1.0, np.nan]), "both", Reject.NONFINITE,
     "effort[1] = nan"),
    ("effort_command", effort_command(6 * MS, [1.0, 2.0, 3.0], ("joint1", "joint2", "joint3")),
     "both", Reject.NAMES, "got ['joint1', 'joint2', 'joint3'], expected ['joint1', 'joint2']"),
    ("effort_controller_commands", cdr.Float64ArrayCodec(3).encode([1.0, 2.0, 3.0]), "both",
     Reject.LENGTH, "3 efforts for 2 joints"),
    ("effort_command", effort_command(4 * MS, [1.0, 2.0]), "both", Reject.STALE,
     "stamp 4000000 ns older than the last accepted 5000000 ns"),
    ("effort_command", b"\x00\x01\x00\x00garbage", "both", Reject.MALFORMED, None),
    ("effort_command", effort_command(6 * MS, [1.0, 2.0]), "feedback", Reject.KIND,
     "effort commands are not accepted (accept = feedback)"),
    ("feedback_command", cdr.encode_feedback(good(6 * MS)), "effort", Reject.KIND,
     "feedback commands are not accepted (accept = effort)"),
]


@pytest.mark.parametrize("topic, data, accept, kind, detail", INTAKE_CASES,
                         ids=[f"{c[3].value}-{c[0]}" for c in INTAKE_CASES])
def test_the_intake_returns_each_kind_as_a_rejection_counted_once(topic, data, accept, kind,
                                                                   detail):
    """PlantInput.take_message (the plant node's path) hands back the guard's Rejection: its
    kind, its detail and, as text, the line the node logs ("effort command rejected: kind:
    detail") and /diagnostics' last_rejection; counted under rejected_<kind>, once."""
    inp = realtime_intake(accept)
    g = inp.guard
    taken, why, _ = inp.take_message(topic, data, 6 * MS)
    assert taken is False and isinstance(why, Rejection) and why is g.last_rejection
    assert why.reason is kind and (detail is None or why.detail == detail), why
    assert str(why) == f"{kind.value}: {why.detail}"
    assert f"effort command rejected: {why}" == f"effort command rejected: {kind}: {why.detail}"
    assert {k: v for k, v in g.rejected.items() if v} == {kind.value: 1}
    counters = inp.counters(realtime=True)
    assert counters[f"rejected_{kind.value}"] == counters["rejected_commands"] == 1
    assert counters["last_rejection"] == str(why)


def test_reject_returns_the_rejection_it_counts_and_keeps():
    g = CommandGuard(JOINTS, (20.0, 20.0), 10 * MS)
    assert g.counters()["last_rejection"] == "" and g.last_rejection is None
    r = g.reject(Reject.MALFORMED, "cut after 3 bytes")
    assert r == Rejection(Reject.MALFORMED, "cut after 3 bytes") and g.last_rejection is r
    assert g.rejected["malformed"] == 1 and g.counters()["last_rejection"] == str(r) == \
        "malformed: cut after 3 bytes"


def test_a_command_ignored_but_not_rejected_has_no_rejection():
    """Valid commands the intake does not take (lock-step: not the awaited stamp; real time: the
    torque disabled) come back without a rejection and leave the last one as it was."""
    g = CommandGuard(JOINTS, (20.0, 20.0), 10 * MS)
    inp = PlantInput(g, DriverTick((20.0, 20.0), lockstep=True), lockstep=True)
    inp.await_stamp(3 * MS)
    assert inp.take_message("effort_command", effort_command(2 * MS, [1.0, 2.0]), 0) == \
        (False, None, 2 * MS)
    assert inp.take_message("effort_command", effort_command(3 * MS, [1.0, 2.0]), 0) == \
        (True, None, 3 * MS)
    assert g.last_rejection is None and g.rejected_total == 0 and inp.ignored == 1
    inp = realtime_intake()
    inp.take_message("effort_command", b"\x00", 6 * MS)
    before = inp.guard.last_rejection
    inp.set_active(False, 6 * MS)
    assert inp.take_message("effort_command", effort_command(7 * MS, [1.0, 2.0]), 7 * MS) == \
        (False, None, 7 * MS)
    assert inp.guard.last_rejection is before and inp.ignored_inactive == 1
