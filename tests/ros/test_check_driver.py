"""scripts/check_driver against fake drivers (tests/fake_driver.py) and the simulated plant.

Each case runs a driver subprocess and `scripts/check_driver` (another subprocess) on the test's
own ROS domain (`ros_env`), listens ~2 s and reads the JSON report. The fake driver with no fault
and the plant node in real-time mode must pass; every broken fake driver must fail, and fail in
the check that names its fault. This machine is shared and not real-time, so the wall-clock
tolerances (latency, delivered rate) are relaxed for the test: `RELAXED`. What the fakes get
wrong is never a timing quantity, except slow_rate (half the rate, far outside any tolerance)
and steady_clock_stamps (stamps ~days off the ROS clock).
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from flexarm_tools.ops import lifetime  # children that die with the test process

REPO = Path(__file__).resolve().parents[2]
FAKE = REPO / "tests" / "ros" / "fake_driver.py"
CHECK = REPO / "scripts" / "check_driver"
PLANT_EXE = REPO / "ros_ws" / "install" / "flexarm_plant" / "lib" / "flexarm_plant" / "plant_node"

DURATION = 2.0
# no wall-clock asserts on a shared 2-core machine: stalls of tens of ms happen
RELAXED = ["--latency-p50-ms", "50", "--latency-p99-ms", "3000", "--rate-tol", "0.2"]
TIMING = ("rate", "jitter", "latency")

# fault -> (exit code, {check id: status that must be reported})
FAULTS = {
    "wrong_names": (1, {"joint_states.names": "FAIL"}),
    "wrong_order": (1, {"elastic_states.names": "FAIL"}),
    "nan_values": (1, {"elastic_states.finite": "FAIL"}),
    "short_arrays": (1, {"joint_states.lengths": "FAIL"}),
    "stamps_backwards": (1, {"joint_states.stamps": "FAIL", "elastic_states.stamps": "FAIL"}),
    "mismatched_stamps": (1, {"pairing": "FAIL"}),
    "slow_rate": (1, {"joint_states.rate": "FAIL", "elastic_states.rate": "FAIL"}),
    "no_elastic": (1, {"elastic_states.topic": "FAIL", "elastic_states.qos": "FAIL",
                       "elastic_states.samples": "FAIL", "pairing": "FAIL"}),
    "best_effort_qos": (1, {"joint_states.qos": "FAIL", "elastic_states.qos": "FAIL"}),
    # latched writers still match (the readers are volatile) but replay history: a warning
    "latched_qos": (0, {"joint_states.qos": "WARN", "elastic_states.qos": "WARN"}),
    "latched_command_reader": (1, {"command_input": "FAIL"}),
    "steady_clock_stamps": (1, {"joint_states.latency": "FAIL", "elastic_states.latency": "FAIL"}),
    "no_command_input": (1, {"command_input": "FAIL"}),
    "empty_elastic_velocity": (0, {"elastic_states.velocity": "WARN"}),
    "no_diagnostics": (0, {"diagnostics": "WARN"}),
}
# words the measured value / detail of the failing check must contain
WORDS = {
    "wrong_names": ("joint_states.names", "shoulder"),
    "wrong_order": ("elastic_states.names", "order"),
    "nan_values": ("elastic_states.finite", "nan"),
    "short_arrays": ("joint_states.lengths", "1 values for 2 names"),
    "stamps_backwards": ("joint_states.stamps", "not increasing"),
    "mismatched_stamps": ("pairing", "250 us"),
    "best_effort_qos": ("joint_states.qos", "best_effort"),
    "latched_qos": ("elastic_states.qos", "stale"),
    "latched_command_reader": ("command_input", "transient_local"),
    "steady_clock_stamps": ("joint_states.latency", "not ROS time"),
    "empty_elastic_velocity": ("elastic_states.velocity", "backward difference"),
}


@contextmanager
def running(cmd, env):
    """A background process, always stopped (SIGTERM, then SIGKILL) when the block ends."""
    p = lifetime.popen([str(c) for c in cmd], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        yield p
    finally:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def src_env(ros_env) -> dict:
    """`ros_env` importing the packages from the source tree (no install space on PYTHONPATH:
    a colcon rebuild started meanwhile by another scripts/ command cannot break the imports),
    and no scripts/setup run inside scripts/check_driver (scripts/test did it)."""
    env = dict(ros_env)
    install = str(REPO / "ros_ws" / "install")
    env["PYTHONPATH"] = ":".join(p for p in env.get("PYTHONPATH", "").split(":")
                                 if p and (not p.startswith(install)
                                           or p.startswith(install + "/flexarm_msgs/")))
    env["FLEXARM_NO_SETUP"] = "1"
    return env


def check_driver(env, tmp_path, *extra, wait=8.0, duration=DURATION):
    out = tmp_path / "report.json"
    cmd = [str(CHECK), "--duration", str(duration), "--wait", str(wait), "--json", str(out),
           *RELAXED, *extra]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120 + wait)
    assert out.exists(), f"no report written (exit {p.returncode}):\n{p.stdout}\n{p.stderr}"
    rep = json.loads(out.read_text())
    return p.returncode, rep, p.stdout + p.stderr


def statuses(rep) -> dict:
    return {c["id"]: c["status"] for c in rep["checks"]}


def _check(rep, cid) -> dict:
    return next(c for c in rep["checks"] if c["id"] == cid)


def test_fault_list_matches_fake_driver():
    """Every fault of the fake driver is tested here (and nothing else)."""
    sys.path.insert(0, str(FAKE.parent))
    try:
        import fake_driver
    finally:
        sys.path.pop(0)
    assert set(fake_driver.FAULTS) == set(FAULTS) | {"none"}


def timing_fails(st: dict) -> set:
    """The checks of a timing quantity that failed: on this shared machine a stall of tens of
    ms in the 2 s window fails jitter (> 1 % of intervals long) without any fault of the driver."""
    return {cid for cid, s in st.items() if s == "FAIL" and cid.rsplit(".", 1)[-1] in TIMING}


def against_fake(fault, env, tmp_path, retry_if, wait=8.0):
    """check_driver against the fake driver with ``fault``: (exit code, report, printed text).
    A second window on the same driver when ``retry_if(statuses)`` holds after the first (a
    machine stall that failed only timing checks); a driver that is slow or irregular itself
    fails both. When both fail only timing checks and a bare loop on this machine cannot keep
    time either (`machine_keeps_time`), the test is skipped with both measurements: the timing
    is not judged, the driver is neither passed nor failed by it. (The same driver: a new one
    would share the graph with the old one's ghost.)"""
    # the driver outlives both windows: each is up to `wait` + 2 s of listening + start-up
    earlier, only_timing = "", []        # per window: its FAILs were timing checks alone
    with running([sys.executable, FAKE, "--fault", fault, "--duration", "120"], env) as drv:
        for attempt in (1, 2):
            window = tmp_path / f"window{attempt}"      # a report of its own each
            window.mkdir()
            rc, rep, out = check_driver(env, window, wait=wait)
            assert drv.poll() is None, drv.stdout.read()
            st = statuses(rep)
            if not retry_if(st):
                return rc, rep, earlier + out
            only_timing.append({c for c, v in st.items() if v == "FAIL"} == timing_fails(st))
            if attempt == 2:
                if all(only_timing):
                    keeps, how = machine_keeps_time()
                    if not keeps:     # not the driver's timing nor the checker's: the machine's
                        pytest.skip(f"timing not judged on this machine now: {how}; both "
                                    f"windows failed only {sorted(timing_fails(st))}")
                return rc, rep, earlier + out
            earlier = f"first window (exit {rc}), retried:\n{out}\nsecond window:\n"


def machine_keeps_time(rate: float = 1000.0, n: int = 2000) -> tuple[bool, str]:
    """Whether this machine wakes a bare loop (no DDS, no driver) on time at the driver's rate:
    at most check_driver's MAX_GAP_FRACTION of the wake-ups more than half a period late (a
    lost sample in its jitter check). On a VM whose host takes the CPU away, even this loop
    under SCHED_FIFO woke late 9 % of the time (an idle machine, 2026-12-17)."""
    from flexarm_tools.ops.check_driver import GAP_FACTOR, MAX_GAP_FRACTION
    period, late = 1.0 / rate, 0
    t = time.perf_counter()
    for _ in range(n):
        t += period
        time.sleep(max(0.0, t - time.perf_counter()))
        if time.perf_counter() - t > (GAP_FACTOR - 1.0) * period:
            late += 1
            t = time.perf_counter()            # count each stall once, not its backlog
    return late <= MAX_GAP_FRACTION * n, (f"{late} of {n} wake-ups of a bare {rate:g} Hz loop "
                                          f"more than {GAP_FACTOR - 1.0:g} period late")


def test_passes_against_good_fake_driver(src_env, tmp_path):
    rc, rep, out = against_fake("none", src_env, tmp_path, lambda st: bool(timing_fails(st)) and
                                {c for c, s in st.items() if s != "PASS"} == timing_fails(st))
    st = statuses(rep)
    assert rc == 0, out
    assert set(st.values()) == {"PASS"}, out
    assert rep["result"] == "PASS"
    for cid in ("joint_states.topic", "joint_states.qos", "joint_states.names", "pairing",
                "elastic_states.velocity", "elastic_states.stamps", "joint_states.rate",
                "joint_states.latency", "command_input", "diagnostics"):
        assert cid in st, out
    # the report is human-readable too: one line per check, the verdict last
    assert out.strip().splitlines()[-1].startswith("result: PASS"), out


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_broken_fake_driver_is_caught(fault, src_env, tmp_path):
    code, expected = FAULTS[fault]
    # a WARN-only fault exits 0: a second window if a stall failed a timing check besides it
    rc, rep, out = against_fake(fault, src_env, tmp_path,
                                lambda st: code == 0 and bool(timing_fails(st)), wait=5.0)
    st = statuses(rep)
    for cid, want in expected.items():
        assert st.get(cid) == want, f"{fault}: {cid} is {st.get(cid)}, expected {want}\n{out}"
    assert rc == code, f"{fault}: exit code {rc}, expected {code}\n{out}"
    # the failing check is named in the printed report
    for cid, want in expected.items():
        assert any(line.startswith(f"{want}  {cid}") for line in out.splitlines()), out
    # and only the fault fails: every other non-timing check passes
    for cid, s in st.items():
        if cid in expected or cid.rsplit(".", 1)[-1] in TIMING:
            continue
        assert s == "PASS", f"{fault}: unrelated check {cid} is {s}\n{out}"
    if fault in WORDS:
        cid, word = WORDS[fault]
        c = _check(rep, cid)
        assert word.lower() in (c["measured"] + " " + c["detail"]).lower(), (fault, c)


def test_usage_errors(src_env):
    p = subprocess.run([str(CHECK), "--duration", "0"], env=src_env, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2
    assert "--duration" in p.stderr


# A zero-torque answer to every state, for a plant that waits for a controller before it runs
# (the handshake of the first real-time sample). The checker itself never sends anything.
RESPONDER = textwrap.dedent("""
    import signal
    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    from flexarm_msgs_cfg import cdr, contract
    from flexarm_msgs_cfg.node_support import WaitLoop
    stop = []
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *a: stop.append(1))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node("zero_torque_responder")
    q = contract.qos("data")
    pub = node.create_publisher(contract.msg_class("effort_command"), contract.EFFORT_COMMAND, q)
    codec = cdr.JointStateCodec(contract.JOINT_NAMES, ("effort",))
    loop = WaitLoop(node)
    def answer(data, info):
        pub.publish(codec.encode(cdr.decode_joint_state(data).stamp_ns))
    loop.subscribe("joint_states", contract.JOINT_STATES, q, answer)
    loop.subscribe("elastic_states", contract.ELASTIC_STATES, q, lambda data, info: None)
    while not stop:
        loop.spin_once(50_000_000)
    node.destroy_node()
    rclpy.shutdown()
""")


def test_passes_against_simulated_plant_realtime(ros_env, src_env, tmp_path):
    assert PLANT_EXE.exists(), f"{PLANT_EXE} not built (scripts/setup)"
    stats = tmp_path / "plant_stats.json"
    plant = [PLANT_EXE, "--ros-args", "-p", "scenario:=paper-3.2-sine", "-p", "mode:=realtime",
             "-p", "rate:=1000.0", "-p", "duration:=120.0", "-p", f"stats_file:={stats}"]
    with running(plant, ros_env) as pl, \
            running([sys.executable, "-c", RESPONDER], src_env) as rs:
        rc, rep, out = check_driver(src_env, tmp_path, wait=60.0)
        alive = pl.poll() is None
        if not alive:
            out += "\n--- plant output ---\n" + pl.stdout.read()
        assert rs.poll() is None, rs.stdout.read()
    assert alive, out
    st = statuses(rep)
    fails = [c for c, s in st.items() if s == "FAIL"]
    timing = [c for c in fails if c.split(".")[-1] in TIMING]
    assert not set(fails) - set(timing), out
    if timing:
        # on this shared VM the simulated plant itself misses its ticks when the host
        # deschedules it: a rate/jitter FAIL is then the right verdict, and the plant's own
        # statistics (its wall clock, not check_driver's) must show that it fell behind
        pst = json.loads(stats.read_text())
        behind = pst["slipped_s"] > 0.01 or pst["missed_fraction"] > 0.01
        assert behind, f"{timing} failed, but the plant kept its rate: {pst}\n{out}"
        print(f"timing checks {timing} failed with the plant behind its clock (slipped "
              f"{pst['slipped_s']:.3f} s, missed {pst['missed_fraction']:.3f}): machine load")
    else:
        assert rc == 0, out
    for cid in ("joint_states.names", "elastic_states.names", "pairing", "joint_states.stamps",
                "elastic_states.velocity", "command_input"):
        assert st[cid] == "PASS", out


# ---------------------------------------------------------------------------- --commands
CMD_CHECKS = ("effort.apply", "effort.hold", "effort.ramp", "feedback.apply", "feedback.hold",
              "feedback.ramp", "feedback.evaluation")
# command mode of the fake driver -> {check: status that must be reported}; the others PASS
COMMAND_MODES = {
    "honest": {},
    "effort_only": {c: "SKIP" for c in CMD_CHECKS if c.startswith("feedback")},
    "retroactive": {"effort.apply": "FAIL", "feedback.apply": "FAIL"},
    # (a plain effort is held only effort_hold_timeout, 10 ms: no_hold keeps that rule)
    "no_hold": {"effort.ramp": "FAIL", "feedback.hold": "FAIL", "feedback.ramp": "FAIL"},
    "no_ramp": {"effort.ramp": "FAIL", "feedback.ramp": "FAIL"},
    "tau0_only": {"feedback.evaluation": "FAIL", "feedback.hold": "FAIL"},
}
# (a check that names a fault may come with others that follow from it: retroactive hold and
# ramp are measured from a misplaced start, tau0-only holds match the law only at first)
MAY_ALSO_FAIL = {"retroactive": {"effort.hold", "effort.ramp", "feedback.hold",
                                 "feedback.ramp", "feedback.evaluation"},
                 "tau0_only": {"feedback.ramp"}}


# (the fake drivers' command modes and the plant under --commands are exercised by hand:
# scripts/check_driver --commands against tests/ros/fake_driver.py --commands MODE; on this
# loaded machine their late ticks made the ROS runs flaky, so the rules are tested on made-up
# joint_states in tests/unit/test_check_commands.py)
def test_command_mode_list_matches_fake_driver():
    sys.path.insert(0, str(FAKE.parent))
    try:
        import fake_driver
    finally:
        sys.path.pop(0)
    assert set(fake_driver.COMMAND_MODES) == set(COMMAND_MODES)
