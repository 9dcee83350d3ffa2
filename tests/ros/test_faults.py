"""Fault injection into the real nodes (processes from the colcon install space, real time at
RT_RATE, 250 Hz unless FLEXARM_TEST_RT_RATE says otherwise, with the sampled law, recorded by the
recorder node): nothing is mocked. Counts of samples are written as seconds of the loop
(``rt_samples``).

* the controller killed (SIGKILL) mid-run: the plant keeps the last (feedback) command for
  hold_timeout, then ramps the torque to zero over ramp_time (no step)
  (joint_states effort, /diagnostics), the recorder goes on writing; a new controller: commands
  flow and the arm tracks again;
* the plant killed: the controller stops commanding (one zero command, then silence) and
  reports the stale states; a new plant: the controller resumes;
* garbage on every topic either node subscribes (NaN, inf, empty and wrong-size arrays, wrong
  names, huge values, stamps out of order and from the future, raw bytes of any length):
  rejected and counted per reason, no crash, the recording complete and readable;
* overspeed / deflection: a latched stop, resumed by ~/set_active false/true; the plant's
  torque switched off and on by its ~/set_active;
* a volatile driver (ROS default QoS) and one without elastic velocities are heard;
* a 60 s soak: RSS of each node flat, no message lost in the recording.

No wall-clock asserts: waits are generous timeouts on conditions; the few timing bounds are
ten or more times what the nodes promise. The nodes run SCHED_FIFO where permitted (this VM is
shared: without it, stalls of other processes decide whether the loop tracks).
"""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flexarm_msgs_cfg import cdr, contract
from flexarm_tools.ops.soak import Rig, mcap_counts, read_json, run_soak
from flexarm_tools.ops import lifetime  # children that die with the test process

from conftest import RT_PERIOD_NS, RT_RATE, rt_samples

pytestmark = pytest.mark.timeout(900)

SCHED = {"sched_priority": 10}          # ignored (a warning) where not permitted
# structural damping: with the torque off (a fault) the link vibrations die out, so the arm a
# new controller finds is a swinging pendulum, not a ringing one (paper-3.2-* has no damping)
SCENARIO = "paper-3.1-sine"
RT = {"plant": SCHED, "controller": SCHED}
# the plant's command_timeout, hold_timeout and ramp_time (defaults, read from the contract so
# they follow it: hold_timeout went from 0.1 s to 0.25 s): the soft stop
TIMEOUT_S, HOLD_S, RAMP_S = (contract.parameter(k).default
                             for k in ("command_timeout", "hold_timeout", "ramp_time"))
WAIT = 120.0                             # generous: start-up, discovery, a loaded machine
J = contract.JOINT_NAMES
M = contract.MODE_NAMES
JS = "/" + contract.JOINT_STATES
ES = "/" + contract.ELASTIC_STATES
CMD = "/" + contract.EFFORT_COMMAND
ARR = "/" + contract.EFFORT_CONTROLLER_COMMANDS
DES = "/" + contract.DESIRED_STATE
PLANT, CTRL = contract.PLANT_NODE, contract.CONTROLLER_NODE


@pytest.fixture(scope="module")
def installed(repo_root):
    """The install space is up to date with the sources (scripts/setup: fast if unchanged)."""
    import os
    subprocess.run(["bash", str(repo_root / "scripts" / "setup")], check=True, timeout=900,
                   env={**os.environ, "FLEXARM_SETUP_QUIET": "1"})
    return repo_root / "ros_ws" / "install"


@pytest.fixture
def make_rig(installed, ros_domain_id, tmp_path):
    rigs = []

    def make(**kw):
        kw.setdefault("plant", {})
        kw.setdefault("controller", {})
        kw["plant"] = {**SCHED, **kw["plant"]}
        kw["controller"] = {**SCHED, **kw["controller"]}
        kw.setdefault("scenario", SCENARIO)
        kw.setdefault("rate", RT_RATE)
        r = Rig(tmp_path / f"run{len(rigs)}", ros_domain_id, **kw)
        rigs.append(r)
        return r
    yield make
    for r in rigs:
        r.close()


# ---------------------------------------------------------------------------- helpers
def value(rig, node, key, default=None):
    d = rig.probe.last_diag(node)
    return default if d is None else d[2].get(key, default)


def count(rig, node, key) -> int:
    return int(value(rig, node, key, 0) or 0)


def wait_diag(rig, node, pred, what, timeout=WAIT):
    """Until the newest /diagnostics status of ``node`` satisfies ``pred(level, message, vals)``;
    fails early if a node process died unexpectedly."""
    def ok():
        for name, p in rig.procs.items():
            if p.returncode is None and not p.alive():
                raise AssertionError(f"{name} exited ({p.p.returncode}):\n{p.text()[-3000:]}")
        d = rig.probe.last_diag(node)
        return d is not None and pred(*d)
    try:
        rig.probe.spin_until(ok, timeout, what)
    except TimeoutError as exc:
        raise AssertionError(f"{exc}; last {node} diagnostics: {rig.probe.last_diag(node)}")


AHEAD_NS = 20_000_000      # injected samples: this far ahead of the clock (< the 50 ms of
                           # the controller's future check), so newer than the live ones


def until_counted(rig, node, key, inject, tries=10, wait=3.0) -> int:
    """Inject until the counter ``key`` of ``node`` grows (an injected sample can be superseded
    unseen by a newer live one on a loaded machine); returns how many were sent."""
    n0 = count(rig, node, key)
    for i in range(1, tries + 1):
        inject()
        try:
            rig.probe.spin_until(lambda: count(rig, node, key) > n0, wait, key)
            return i
        except TimeoutError:
            continue
    raise AssertionError(f"{node}: {key} not counted after {tries} injections: "
                         f"{rig.probe.last_diag(node)}")


def stop_clean(proc, sig=signal.SIGINT):
    rc = proc.stop(sig, 60.0)
    assert rc == 0, f"{proc.name}: exit code {rc} on {signal.Signals(sig).name}\n{proc.text()}"
    assert "Traceback" not in proc.text(), proc.text()


def effort_of(data) -> tuple[int, np.ndarray]:
    rec = cdr.decode_joint_state(data)
    return rec.stamp_ns, rec.effort


def read_recording(path: Path) -> dict:
    """{topic: [(log_time ns, raw bytes)]}; every message of the file iterated (rosbags)."""
    from rosbags.highlevel import AnyReader
    out: dict = {}
    with AnyReader([path]) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, bytes(raw)))
    return out


def assert_recording_complete(path: Path, plant_stats: Path | None = None) -> dict:
    """The file opens, every message is read back; every state the plant says it published
    is in it (0 lost)."""
    msgs = read_recording(path)
    counts = mcap_counts(path)
    assert counts["__iterated__"] == sum(len(v) for v in msgs.values())
    if plant_stats is not None:
        st = read_json(plant_stats)
        for topic in (JS, ES):
            assert len(msgs.get(topic, [])) == st["published_states"], \
                (topic, len(msgs.get(topic, [])), st["published_states"])
    return msgs


# ---------------------------------------------------------------------------- controller killed
def test_controller_killed_then_restarted(make_rig):
    rig = make_rig(duration=300.0)
    rig.probe.watch_diagnostics()
    rig.start_all(record=True)
    plant = rig.procs["plant"]
    # > 1.1 s of answers: each answer is two commands now (the feedback command and the effort)
    wait_diag(rig, PLANT, lambda lv, m, v: int(v["accepted_commands"]) > rt_samples(2.2),
              "the plant obeying the controller")
    t_kill = time.time_ns()
    rig.procs["controller"].kill9()
    wait_diag(rig, PLANT, lambda lv, m, v: v["in_timeout"] == "True"
              and int(v["command_timeouts"]) >= 1 and lv == 1 and "timeout" in m,
              "the plant reporting the command timeout")
    size0 = rig.mcap.stat().st_size
    rig.probe.spin(3.0)                                  # the recorder chunks every second
    assert rig.mcap.stat().st_size > size0, "the recorder stopped writing"
    accepted_before = count(rig, PLANT, "accepted_commands")
    t_restart = time.time_ns()
    rig.start_controller()
    wait_diag(rig, PLANT, lambda lv, m, v: int(v["accepted_commands"])
              > accepted_before + rt_samples(2.0) and v["in_timeout"] == "False",
              "the plant obeying the new controller")
    rig.probe.spin(3.0)
    t_end = time.time_ns()
    stop_clean(plant, signal.SIGTERM)                   # mid-run (duration 300 s)
    stop_clean(rig.procs["controller"], signal.SIGINT)
    stop_clean(rig.procs["recorder"], signal.SIGINT)
    msgs = assert_recording_complete(rig.mcap, rig.plant_stats)

    # the commands of the first controller, and the states after it died
    cmds = [(t, *effort_of(d)) for t, d in msgs[CMD]]
    first = [c for c in cmds if c[0] < t_kill]
    second = [c for c in cmds if c[0] > t_restart]
    assert len(first) > rt_samples(1.0) and len(second) > rt_samples(2.0)
    last_log = max(c[0] for c in first)        # ~ when the plant got the last command
    # the stamp of the first state the new controller answered: the recorder may receive its
    # first commands late (it subscribes a new publisher on discovery, then gets its history),
    # so their log times can be later than when the plant applied them
    new_log = min(c[1] for c in second)
    states = [effort_of(d) for _, d in msgs[JS]]
    gap = [(s, e) for s, e in states if last_log < s < new_log]
    assert len(gap) > rt_samples(1.0), "no states recorded while the controller was dead"
    stamps = np.array([s for s, _ in gap])
    assert np.diff(stamps).max() < 0.5e9, "the recording has a hole while the controller was dead"
    # zero torque from hold_timeout + ramp_time after the last command on (+ 0.15 s for
    # scheduling), up to shortly before the new controller's first command reached the
    # recorder (the plant may have had it a little earlier)
    late = [(s, e) for s, e in gap
            if last_log + (HOLD_S + RAMP_S) * 1e9 + 150e6 < s < min(new_log - 100e6, t_restart)]
    assert len(late) > rt_samples(1.0)
    bad = [((s - last_log) * 1e-6, e) for s, e in late if not np.array_equal(e, [0.0, 0.0])]
    assert not bad, f"torque while the controller was dead (ms after its last command): {bad[:5]}"
    # before the kill the torque was the controller's (not zero)
    assert any(np.abs(e).max() > 0 for s, e in states if s < t_kill)
    # tracking again: the new controller's commands are applied ...
    applied = [e for s, e in states if s > new_log + 0.5e9]
    assert applied and np.mean([np.abs(e).max() > 0 for e in applied]) > 0.9
    # ... and theta follows theta_d (its trajectory restarts at the new controller's first state)
    des = {cdr.decode_joint_state(d).stamp_ns: cdr.decode_joint_state(d).position
           for t, d in msgs[DES] if t > new_log}
    js = {cdr.decode_joint_state(d).stamp_ns: cdr.decode_joint_state(d).position
          for t, d in msgs[JS]}
    err = np.array([np.abs(js[s] - des[s][:2]).max() for s in sorted(des) if s in js])
    assert len(err) > rt_samples(2.0)
    last_s = err[-rt_samples(1.0):]                               # the last second
    assert last_s.max() < 0.1, last_s.max()                       # rad; 10 deg sine amplitude
    st = read_json(rig.plant_stats)
    assert st["command_timeouts"] >= 1 and st["error"] == ""
    assert t_end > t_restart


# ---------------------------------------------------------------------------- plant killed
def test_plant_killed_controller_stops_then_resumes(make_rig):
    rig = make_rig(duration=300.0)
    rig.probe.watch_diagnostics()
    cmds = rig.probe.watch("cmd", "effort_command", qos=contract.qos("reader"))
    states = rig.probe.watch("js", "joint_states", qos=contract.qos("reader"))
    rig.start_all(record=True)
    wait_diag(rig, CTRL, lambda lv, m, v: int(v["answered"]) > rt_samples(1.0),
              "the controller answering")
    # the probe itself matched and hearing both (discovery is per pair of participants: the
    # nodes talking says nothing about the probe; below it measures the end of both streams)
    rig.probe.spin_until(lambda: len(states) > rt_samples(0.5) and len(cmds) > rt_samples(0.5),
                         WAIT,
                         "the probe receiving joint_states and effort_command")
    slipped0 = float(value(rig, CTRL, "slipped_s", 0.0))
    rig.procs["plant"].kill9()
    t_kill = time.time_ns()
    wait_diag(rig, CTRL, lambda lv, m, v: v["fault"] == "stale" and lv == 1
              and "stale" in m and v["commanding"] == "False", "the controller reporting stale")
    rig.probe.spin(2.0)
    n_after = len(cmds)
    rig.probe.spin(2.0)
    assert len(cmds) == n_after, "commands after the stale stop"
    # after the last state: answers to states already published (the controller may be a
    # sample or two behind the probe), then one zero command (the stop), then silence. The
    # probe may lack the plant's very last states (a SIGKILLed writer cannot repair a sample a
    # slow reader missed): answers to states stamped after the probe's last one but before the
    # kill are published ones too, at most one per period in between
    last_state = max(t for t, _ in states)
    last_stamp = max(effort_of(d)[0] for _, d in states)
    missed = max(0, (t_kill - last_stamp) // RT_PERIOD_NS)    # periods
    tail = [(t, *effort_of(d)) for t, d in cmds if t > last_state]
    zeros = [c for c in tail if np.array_equal(c[2], [0.0, 0.0])]
    assert len(zeros) == 1 and zeros[0] is tail[-1], tail
    assert all(c[1] <= t_kill for c in tail) and len(tail) <= 5 + missed, (tail, missed)
    stale_s = 50 / RT_RATE                    # stale_periods (default 50) x the period
    # on the controller's running clock: once, right after the kill, its process did not run
    # for ~2.6 s (it stopped 50 ms after it ran again; it counts such gaps as slipped_s)
    stalled = float(value(rig, CTRL, "slipped_s", 0.0)) - slipped0
    assert (zeros[0][0] - last_state) * 1e-9 - stalled < 10 * stale_s + 0.5, stalled
    assert t_kill > 0
    assert count(rig, CTRL, "fault_stale") >= 1 and count(rig, CTRL, "zero_commands") >= 1
    # a new plant: states again, the controller resumes by itself (self-resetting fault)
    resumes = count(rig, CTRL, "resumes")
    rig.start_plant(min_subscribers=2)
    wait_diag(rig, CTRL, lambda lv, m, v: int(v["resumes"]) > resumes
              and v["commanding"] == "True" and lv == 0, "the controller resuming")
    n0 = len(cmds)
    rig.probe.spin(2.0)
    assert len(cmds) > n0 + rt_samples(0.5)
    stop_clean(rig.procs["controller"], signal.SIGTERM)
    stop_clean(rig.procs["plant"], signal.SIGINT)
    stop_clean(rig.procs["recorder"], signal.SIGINT)
    assert_recording_complete(rig.mcap)


# ---------------------------------------------------------------------------- garbage
def _raw_garbage():
    """Serialized messages of wrong length or content. (Not b"": a zero-length message never
    reaches a reader in another process, and with Fast DDS it stalls the sending writer's
    reliable stream from then on: the sender's problem, invisible to the nodes.)"""
    valid = cdr.encode_joint_state(1, J, effort=[1.0, 2.0])
    # (DDS pads a payload to a multiple of 4 bytes with zeros: valid[:-3] would arrive whole)
    return [b"\x00", b"\x00\x01\x00\x00", valid[:-8], valid[:13], bytes(range(64)),
            b"\x00\x01\x00\x00" + b"\xff" * 40,                  # absurd sequence lengths
            b"\x07\x07\x00\x00" + valid[4:]]                     # unknown encapsulation


def test_garbage_on_every_input_is_rejected_and_counted(make_rig):
    rig = make_rig(duration=300.0, plant={"command_input": "both"})
    p = rig.probe
    p.watch_diagnostics()
    live = p.watch("js", "joint_states", qos=contract.qos("reader"))
    rig.start_all(record=True)
    wait_diag(rig, CTRL, lambda lv, m, v: int(v["answered"]) > rt_samples(0.5),
              "the controller answering")
    wait_diag(rig, PLANT, lambda lv, m, v: int(v["accepted_commands"]) > rt_samples(0.5),
              "commands")
    inj = {k: p.publisher(k) for k in ("effort_command", "effort_controller_commands",
                                       "joint_states", "elastic_states")}
    p.spin_until(lambda: all(pub.get_subscription_count() >= 2 for pub in inj.values()),
                 WAIT, "the injectors matched by the nodes and the recorder")
    base_p = dict(p.last_diag(PLANT)[2])
    base_c = dict(p.last_diag(CTRL)[2])
    now = time.time_ns
    sent = {"plant": {"nonfinite": 0, "length": 0, "names": 0, "stale": 0, "malformed": 0,
                      "clamped": 0},
            "controller": {"malformed": 0, "names": 0, "length": 0, "future": 0}}
    injected_states = {"js": 0, "es": 0}
    injected_cmd = []                    # what went on effort_command (the recording's CMD)

    def cmd(names, effort, stamp=None, reason=None):
        inj["effort_command"].publish(cdr.encode_joint_state(stamp or now(), names,
                                                             effort=effort))
        sent["plant"][reason] += 1
        injected_cmd.append(reason)

    def arr(data, reason):
        inj["effort_controller_commands"].publish(_float64_array(data))
        sent["plant"][reason] += 1
    # --- the plant's inputs
    nan, inf = math.nan, math.inf
    cmd(J, [nan, 0.0], reason="nonfinite")
    cmd(J, [0.0, inf], reason="nonfinite")
    cmd(J, [-inf, nan], reason="nonfinite")
    cmd(J, [], reason="length")
    cmd(J, [1.0], reason="length")
    cmd(J, [1.0, 2.0, 3.0], reason="length")
    cmd(("shoulder", "elbow"), [1.0, 2.0], reason="names")
    cmd(("joint1", "joint1"), [1.0, 2.0], reason="names")
    cmd(("joint1",), [1.0], reason="names")
    cmd(("joint1", "joint2", "joint3"), [1.0, 2.0, 3.0], reason="names")
    cmd(J, [1e300, -1e300], stamp=now() - 2_000_000_000, reason="stale")     # out of order
    cmd(J, [1.0, 1.0], stamp=now() + 5_000_000_000, reason="stale")          # never published
    cmd(J, [1.0, 1.0], stamp=1, reason="stale")
    for b in _raw_garbage():
        inj["effort_command"].publish(b)
        sent["plant"]["malformed"] += 1
        injected_cmd.append("malformed")
    arr([nan, 1.0], "nonfinite")
    arr([1.0, inf], "nonfinite")
    arr([], "length")
    arr([1.0], "length")
    arr([1.0, 2.0, 3.0], "length")
    for b in (b"\x00\x01", b"\x00\x01\x00\x00" + b"\xff" * 12, bytes(range(40)),
              _float64_array([1.0, 2.0])[:-5]):
        inj["effort_controller_commands"].publish(b)
        sent["plant"]["malformed"] += 1
    # --- the controller's inputs (unpaired: never a complete sample)
    for b in _raw_garbage():
        inj["joint_states"].publish(b)
        inj["elastic_states"].publish(b)
        sent["controller"]["malformed"] += 2
        injected_states["js"] += 1
        injected_states["es"] += 1
    s = now()
    for names, kw, reason in (
            (("shoulder", "elbow"), dict(position=[0, 0], velocity=[0, 0]), "names"),
            (J, dict(position=[], velocity=[]), "length"),
            (J, dict(position=[0.0, 0.0, 0.0], velocity=[0.0, 0.0]), "length"),
            (J, dict(position=[0.0, 0.0]), "length")):          # velocity missing
        inj["joint_states"].publish(cdr.encode_joint_state(s, names, **kw))
        sent["controller"][reason] += 1
        injected_states["js"] += 1
    for names, kw, reason in (
            (("link1_mode1", "link1_mode2"), dict(position=[0, 0]), "names"),
            (M, dict(position=[]), "length"),
            (M, dict(position=[0.0] * 4, velocity=[0.0] * 3), "length")):
        inj["elastic_states"].publish(cdr.encode_joint_state(s, names, **kw))
        sent["controller"][reason] += 1
        injected_states["es"] += 1

    def pair(stamp, q, q_dot):
        inj["joint_states"].publish(cdr.encode_joint_state(stamp, J, q[:2], q_dot[:2], [0, 0]))
        inj["elastic_states"].publish(cdr.encode_joint_state(stamp, M, q[2:], q_dot[2:]))
        injected_states["js"] += 1
        injected_states["es"] += 1
    rest_q, rest_q_dot = [-math.pi / 2, 0, 0, 0, 0, 0], [0.0] * 6
    pair(now() + 10_000_000_000, rest_q, rest_q_dot)          # 10 s in the future: rejected
    sent["controller"]["future"] += 1
    p.spin(1.0)
    # complete samples with bad values: a self-resetting stop each, resumed by the live states
    faults0 = {k: count(rig, CTRL, f"fault_{k}") for k in ("nonfinite", "stamp_backwards")}
    nonfinite_sent = 0
    for q, q_dot in ((rest_q[:1] + [nan] + rest_q[2:], rest_q_dot),
                  (rest_q, rest_q_dot[:3] + [inf] + rest_q_dot[4:])):
        nonfinite_sent += until_counted(rig, CTRL, "fault_nonfinite",
                                        lambda: pair(now() + AHEAD_NS, q, q_dot))
        wait_diag(rig, CTRL, lambda lv, m, v: v["commanding"] == "True",
                  "the controller resuming after a bad sample")
    # a valid sample stamped 3 s back: stamps backwards, a stop, resumed by the live states
    until_counted(rig, CTRL, "fault_stamp_backwards",
                  lambda: pair(now() - 3_000_000_000, rest_q, rest_q_dot))
    wait_diag(rig, CTRL, lambda lv, m, v: v["commanding"] == "True", "commanding again")
    p.spin(1.5)                                        # the next diagnostics carry the counts
    dp, dc = p.last_diag(PLANT)[2], p.last_diag(CTRL)[2]

    def delta(d, base, key):
        return int(d[key]) - int(base[key])
    # the plant: every bad command rejected with its reason, nothing else rejected so
    for reason in ("nonfinite", "length", "names", "malformed"):
        assert delta(dp, base_p, f"rejected_{reason}") == sent["plant"][reason], (reason, dp)
    assert delta(dp, base_p, "rejected_stale") >= sent["plant"]["stale"]
    assert int(dp["commands_received"]) - int(base_p["commands_received"]) >= \
        sum(sent["plant"].values())
    for reason in ("malformed", "names", "length", "future"):
        assert delta(dc, base_c, f"rejected_{reason}") == sent["controller"][reason], \
            (reason, dc)
    assert 2 <= int(dc["fault_nonfinite"]) - faults0["nonfinite"] <= nonfinite_sent
    assert int(dc["fault_stamp_backwards"]) - faults0["stamp_backwards"] >= 1
    assert dc["latched"] == "False" and dc["commanding"] == "True"
    # nothing crashed, the loop goes on
    for name in ("plant", "controller", "recorder"):
        assert rig.procs[name].alive(), rig.procs[name].text()
    n0 = count(rig, CTRL, "answered")
    p.spin(2.0)
    assert count(rig, CTRL, "answered") > n0 + rt_samples(0.5)
    assert len(live) > 0
    # last, a valid command of huge values: clamped to effort_limit and applied. (Even 1 ms of
    # the elbow's 10 N m spins the elbow at ~8 rad/s, H^-1[1, 1] = 800: the controller may well
    # stop for overspeed after it, which is what it is for; so nothing is checked after it but
    # the count and that everything still runs.)
    arr([1e300, -1e300], "clamped")
    p.spin_until(lambda: count(rig, PLANT, "clamped_commands")
                 > int(base_p["clamped_commands"]), WAIT, "the clamp counted")
    for name in ("plant", "controller", "recorder"):
        assert rig.procs[name].alive(), rig.procs[name].text()
    stop_clean(rig.procs["plant"], signal.SIGINT)
    stop_clean(rig.procs["controller"], signal.SIGINT)
    stop_clean(rig.procs["recorder"], signal.SIGINT)
    msgs = read_recording(rig.mcap)        # garbage included: the file is complete, readable
    st = read_json(rig.plant_stats)
    assert len(msgs[JS]) == st["published_states"] + injected_states["js"]
    assert len(msgs[ES]) == st["published_states"] + injected_states["es"]
    # every effort command published is in it: the controller's and the injected ones (the
    # controller answers each sample with three commands now, feedback, effort and array, so
    # the plant's accepted_commands is about three times the effort commands, not twice)
    ctrl_st = read_json(rig.controller_stats)
    assert len(msgs[CMD]) == ctrl_st["published_effort_command"] + len(injected_cmd)
    assert len(msgs[CMD]) >= st["commands_received_effort_command"]


def _float64_array(values) -> bytes:
    """Serialized std_msgs/Float64MultiArray with an empty layout."""
    import struct
    out = bytearray(b"\x00\x01\x00\x00") + struct.pack("<III", 0, 0, len(values))
    if values:
        out += b"\x00" * ((-(len(out) - 4)) % 8)
        out += struct.pack(f"<{len(values)}d", *values)
    return bytes(out)


# ---------------------------------------------------------------------------- latched, activation
def test_latched_faults_and_activation(make_rig):
    rig = make_rig(duration=300.0)
    p = rig.probe
    p.watch_diagnostics()
    cmds = p.watch("cmd", "effort_command", qos=contract.qos("reader"))
    live = p.watch("js", "joint_states", qos=contract.qos("reader"))
    rig.start_all(record=True)
    wait_diag(rig, CTRL, lambda lv, m, v: int(v["answered"]) > rt_samples(0.5),
              "the controller answering")
    js = p.publisher("joint_states")
    es = p.publisher("elastic_states")
    p.spin_until(lambda: js.get_subscription_count() >= 1 and es.get_subscription_count() >= 1,
                 WAIT, "the injector matched")

    def glitch(q, q_dot):
        """A sensor glitch: one sample, stamped ahead of the live ones (so it is the newest when
        the controller looks; a live sample newer than it would supersede it unseen)."""
        s = time.time_ns() + AHEAD_NS
        js.publish(cdr.encode_joint_state(s, J, q[:2], q_dot[:2], [0, 0]))
        es.publish(cdr.encode_joint_state(s, M, q[2:], q_dot[2:]))
    for kind, q, q_dot in (("overspeed", [-1.5, 0, 0, 0, 0, 0], [50.0, 0, 0, 0, 0, 0]),
                        ("deflection", [-1.5, 0, 0.5, 0, 0, 0], [0.0] * 6)):
        until_counted(rig, CTRL, f"fault_{kind}", lambda: glitch(q, q_dot))
        wait_diag(rig, CTRL, lambda lv, m, v: v["fault"] == kind and v["latched"] == "True"
                  and lv == 2, f"a latched {kind} stop")
        p.spin(1.0)
        n = len(cmds)
        p.spin(1.5)
        assert len(cmds) == n, f"commands while latched ({kind})"
        assert count(rig, CTRL, f"fault_{kind}") >= 1
        assert p.set_active(CTRL, False).success
        resumes = count(rig, CTRL, "resumes")
        assert p.set_active(CTRL, True).success
        wait_diag(rig, CTRL, lambda lv, m, v: int(v["resumes"]) > resumes and lv == 0
                  and v["commanding"] == "True", f"resuming after the {kind} stop")
        n = len(cmds)
        p.spin(1.0)
        assert len(cmds) > n + rt_samples(0.3)
    # the controller deactivated: its commands ramped to zero (ramp_time), one zero command,
    # then silence; activated: commands again
    r = p.set_active(CTRL, False)
    assert r.success and "inactive" in r.message
    p.spin(RAMP_S + 0.5)
    n = len(cmds)
    p.spin(1.5)
    assert len(cmds) == n and np.array_equal(effort_of(cmds[-1][1])[1], [0.0, 0.0])
    wait_diag(rig, CTRL, lambda lv, m, v: v["fault"] == "inactive", "the controller inactive")
    assert p.set_active(CTRL, True).success
    p.spin_until(lambda: len(cmds) > n + rt_samples(0.3), WAIT, "commands again")
    # the plant deactivated: the torque ramped to zero (effort of joint_states), activated:
    # torque again
    assert p.set_active(PLANT, False).success
    wait_diag(rig, PLANT, lambda lv, m, v: v["torque_enabled"] == "False" and lv == 1,
              "the plant's torque disabled")
    p.spin(RAMP_S + 0.2)
    k = len(live)
    p.spin(1.0)
    assert all(np.array_equal(effort_of(d)[1], [0.0, 0.0]) for _, d in live[k:])
    # (counted in the next /diagnostics, ~1 s after the one that reported the change)
    p.spin_until(lambda: count(rig, PLANT, "ignored_inactive") > 0, WAIT,
                 "the commands ignored while inactive counted")
    assert p.set_active(PLANT, True).success
    wait_diag(rig, PLANT, lambda lv, m, v: v["torque_enabled"] == "True" and lv == 0,
              "the plant's torque enabled")
    k = len(live)
    p.spin(1.0)
    assert np.mean([np.abs(effort_of(d)[1]).max() > 0 for _, d in live[k:]]) > 0.9
    for name in ("plant", "controller", "recorder"):
        stop_clean(rig.procs[name], signal.SIGINT)
    assert_recording_complete(rig.mcap)


# ---------------------------------------------------------------------------- other drivers
FAKE = Path(__file__).resolve().parent / "fake_driver.py"


# "none": the fake driver's default QoS is the ROS default, volatile (its former fault
# "volatile_qos" became the default when the nodes' topics became volatile, issue 12)
@pytest.mark.parametrize("fault", ["none", "empty_elastic_velocity"])
def test_driver_variants_are_heard(make_rig, fault):
    """A driver with the ROS default (volatile) QoS matches the controller and the recorder; one
    without elastic velocities gets commands computed with delta' from a backward difference."""
    rig = make_rig()
    p = rig.probe
    p.watch_diagnostics()
    cmds = p.watch("cmd", "effort_command", qos=contract.qos("reader"))
    rig.start_recorder()
    rig.start_controller()
    rig.wait_readers((JS, ES), CTRL)
    drv = lifetime.popen([sys.executable, str(FAKE), "--fault", fault, "--duration", "60",
                          "--rate", repr(RT_RATE)],
                           env={**rig.env, "PYTHONPATH": rig.env.get("PYTHONPATH", "")},
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        p.spin_until(lambda: len(cmds) > rt_samples(0.5), WAIT,
                     "commands answering the fake driver")
        # the recorder subscribes a topic when it discovers its publisher (with the publisher's
        # QoS, as rosbag2 does): a driver started after it is recorded from then on, from when
        # the driver's writers match the new readers (DDS endpoint discovery: up to seconds;
        # a volatile writer keeps nothing for a late reader)
        p.spin_until(lambda: all(f"recording {t} " in rig.procs["recorder"].text()
                                 for t in (JS, ES)), WAIT, "the recorder subscribing")
        n = len(cmds)
        p.spin_until(lambda: len(cmds) > n + rt_samples(8.0), WAIT, "more commands")
        assert drv.poll() is None
    finally:
        drv.terminate()
        out = drv.communicate(timeout=30)[0]
    assert "Traceback" not in out, out
    wait_diag(rig, CTRL, lambda lv, m, v: int(v["answered"]) > rt_samples(0.5), "diagnostics")
    if fault == "empty_elastic_velocity":
        assert count(rig, CTRL, "delta_rate_estimated") > rt_samples(0.5)
    stop_clean(rig.procs["controller"], signal.SIGINT)
    stop_clean(rig.procs["recorder"], signal.SIGINT)
    msgs = read_recording(rig.mcap)
    assert len(msgs[JS]) > rt_samples(0.5) and len(msgs[CMD]) > rt_samples(0.5)
    if fault == "none":
        assert "volatile" in rig.procs["recorder"].text()


# ---------------------------------------------------------------------------- soak
def test_soak_60s(installed, ros_domain_id, tmp_path):
    """60 s at RT_RATE with recording: RSS of each node flat, no message lost in the file."""
    s = run_soak(tmp_path / "soak", ros_domain_id, duration=60.0, rate=RT_RATE,
                 node_params=SCHED)
    import json
    (tmp_path / "soak.json").write_text(json.dumps(s, indent=1, default=str))
    print(json.dumps(s, indent=1, default=str))
    assert s["error"] == "" and s["mcap_error"] == "", s
    assert s["exit_codes"] == {"recorder": 0, "controller": 0, "plant": 0}, s
    assert not s["tracebacks"]
    # a message missing from the file is one the recorder's middleware reported lost
    assert all(m["reported_lost"] == m["lost"] for m in s["messages"].values()), s["messages"]
    assert s["lost"] == 0, s["messages"]
    for topic, m in s["messages"].items():
        assert m["published"] and m["lost"] == 0, (topic, m)
    for node in ("plant", "controller"):
        r = s["rss_mb"][node]
        assert r["samples"] >= 50 and r["growth"] < 10.0, (node, r)
    assert s["ok"]
