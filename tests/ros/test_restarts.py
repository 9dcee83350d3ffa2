"""Restarting the controller into a running real-time plant (issue 12, item 10): an everyday
operation (the arm held, the controller killed and started again) that must work every time with
the transport the nodes use by default.

One plant (real time at RT_RATE, conftest, ``min_subscribers: 0``, so it runs without readers) runs through
the whole test; the controller is started, tracks, is killed with SIGKILL (no chance to clean
up its DDS resources), and started again, 20 times. Every restart must track again: the plant
accepts the new controller's commands (its /diagnostics counters), its joint_states carry their
nonzero torque, and theta follows the new controller's theta_d. No retry: one restart that is
never heard fails the test.

The probe measures without disturbing or being starved: a first start of the controller before
the plant fills the install space's numba cache (a cold compile took over 90 s here), its
readers are best effort with a bounded history and its DDS threads run SCHED_FIFO one below the
nodes (a reliable probe in the normal-priority test process stalled for good under load), and
tracking is judged on half a second of samples of both streams received once the error of the
restart has decayed (``settle_s``: the arm swung freely between two controllers; judged 1.5 s
after the plant obeyed, it was still falling at the rate Lambda of (3.50): 0.117 -> 0.073 rad).

The transport is the one users get: the nodes' own Fast DDS profile (user data over UDPv4 on
127.0.0.1, node_support.dds_environment; docs/nodes.md, "Transport"). On rmw_fastrtps's
shared-memory default one restart in 20-30 was lost for good on the loaded machine: the new
controller took the killed one's shared-memory port, and the plant wrote into a segment it had
replaced or re-created (Fast DDS 2.14.5); with the profile no node opens such a port.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from flexarm_msgs_cfg import cdr, contract, node_support
from flexarm_msgs_cfg.dds_env import SOCKET_BUFFER_BYTES
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_tools.ops.soak import Rig

from conftest import RT_RATE, rt_samples

pytestmark = pytest.mark.timeout(1800)

RESTARTS = 20
SCHED = {"sched_priority": 10}          # ignored (a warning) where not permitted
WAIT = 90.0                              # per restart: start-up and discovery, a loaded machine
COMPILE_WAIT = 600.0                     # the first start with a cold numba cache
# the probe's reader history: the newest second. The test process's Python thread,
# starved on the loaded machine, takes fewer samples than the nodes publish (measured: ~25 of
# 1000 a second); a deeper history made it work through an ever older backlog (a 100 s one
# had it take 2,189 states stamped in the 90 s after the plant obeyed), a bounded one hands it
# the newest samples whenever it runs
PROBE_DEPTH = rt_samples(1.0)
PLANT, CTRL = contract.PLANT_NODE, contract.CONTROLLER_NODE
SCENARIO = "paper-3.1-sine"
TRACK_TOL = 0.1                          # rad: theta within it of theta_d (the sine's 10 deg)


def settle_s(scenario) -> float:
    """Seconds after the plant obeys a restarted controller until theta must follow theta_d
    within TRACK_TOL / 2. Between two controllers the plant ramps the torque to zero and the arm
    swings freely about the offset, within its amplitude (about the sine's), while theta_d goes
    on: an initial error up to twice the amplitude. On the sliding surface of law 3.1,
    s = q~' + Lambda q~ = 0 (3.50), it decays as exp(-Lambda t) (measured here: 0.117 -> 0.073 rad
    in 0.5 s, 1.5 s after the plant obeyed: the rate Lambda_theta = 1/s)."""
    lam = min(scenario.controller.Lambda[:2])
    worst = 2.0 * max(scenario.trajectory.amplitude)
    return float(np.log(worst / (TRACK_TOL / 2)) / lam)


@pytest.fixture(scope="module")
def installed(repo_root):
    subprocess.run(["bash", str(repo_root / "scripts" / "setup")], check=True, timeout=900,
                   env={**os.environ, "FLEXARM_SETUP_QUIET": "1"})
    return repo_root / "ros_ws" / "install"


@pytest.fixture
def users_transport(monkeypatch):
    """No transport setting in the environment: what a user's shell has (the nodes then load
    their own profile, node_support.dds_environment)."""
    for var in ("FASTDDS_BUILTIN_TRANSPORTS", node_support.PROFILES_ENV):
        monkeypatch.delenv(var, raising=False)


# a participant's own Fast DDS shared-memory ports: the fastrtps_port<N> segments it maps whose
# N is one of its own UDP ports (Fast DDS numbers a participant's shared-memory ports like its
# UDP ones; the ports of peers it writes to are mapped too, and are not its own)
OWN_PORTS = r"""
import os, re, sys, time
if sys.argv[1] == "nodes":
    from flexarm_msgs_cfg.node_support import dds_environment
    dds_environment(os.environ)
import rclpy
rclpy.init()
node = rclpy.create_node("shm_probe")
time.sleep(0.5)
import socket
inodes = {}
for fd in os.listdir("/proc/self/fd"):
    try:
        m = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(f"/proc/self/fd/{fd}"))
    except OSError:
        continue
    if m:
        inodes[m.group(1)] = int(fd)
rows = [line.split() for line in open("/proc/net/udp").readlines()[1:]]
udp = {int(f[1].rsplit(":", 1)[1], 16) for f in rows if f[9] in inodes}
shm = {int(line.split("/dev/shm/fastrtps_port")[1].split()[0]) for line in open("/proc/self/maps")
       if "/dev/shm/fastrtps_port" in line}
# the receive buffers of the participant's discovery and user-data sockets (7400 + 250 d + ...)
domain = int(os.environ.get("ROS_DOMAIN_ID") or 0)
base = 7400 + 250 * domain
rcvbuf = []
for f in rows:
    port = int(f[1].rsplit(":", 1)[1], 16)
    if f[9] in inodes and base + 10 <= port < base + 250:
        with socket.socket(fileno=os.dup(inodes[f[9]])) as sock:
            rcvbuf.append(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
print(len(udp), len(shm & udp), min(rcvbuf))
"""


def test_the_nodes_open_no_shared_memory_port(users_transport, tmp_path):
    """With the nodes' environment (their profile: user data over UDPv4 on 127.0.0.1) a
    participant opens no shared-memory port of its own, where a plain rclpy participant under
    LOCALHOST discovery does (rmw_fastrtps registers shared memory + UDPv4 itself; Fast DDS
    2.14.5 then creates a shared-memory port for user data, the transport a restarted controller
    was lost on; docs/nodes.md, "Transport"); and its receivers get the profile's socket
    buffers (docs/nodes.md, "Socket buffers")."""
    own, rcvbuf = {}, {}
    for kind in ("plain", "nodes"):
        r = subprocess.run([sys.executable, "-c", OWN_PORTS, kind], cwd=tmp_path,
                           env={**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"},
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        udp, shm, rcvbuf[kind] = map(int, r.stdout.split()[-3:])
        assert udp >= 2, (kind, r.stdout)          # discovery and user data on UDP
        own[kind] = shm
    assert own["plain"] >= 1, own
    assert own["nodes"] == 0, own
    # the profile's socket buffers, as far as the kernel allows (it doubles a request and caps it
    # at net.core.rmem_max): the default overflowed under load (config/fastdds_profile.xml)
    with open("/proc/sys/net/core/rmem_max") as fh:
        cap = int(fh.read())
    assert rcvbuf["nodes"] >= 2 * min(SOCKET_BUFFER_BYTES, cap), rcvbuf


def plant_counter(rig, key) -> int:
    d = rig.probe.last_diag(PLANT)
    return 0 if d is None else int(d[2].get(key, 0) or 0)


PLANT_KEYS = ("sample", "commands_received", "accepted_commands", "rejected_commands",
              "last_rejection", "in_timeout", "driver_state", "command_timeouts")
CTRL_KEYS = ("states_received_joint", "states_received_elastic", "answered", "commanding",
             "fault", "latched", "stops", "published_effort_command")


def shm_ports(pid: int) -> list:
    """The Fast DDS shared-memory ports a process has mapped (its own listening port and the
    ports it writes to)."""
    try:
        with open(f"/proc/{pid}/maps") as fh:
            return sorted({line.split("/dev/shm/")[1].split()[0] for line in fh
                           if "/dev/shm/fastrtps_port" in line})
    except OSError:
        return []


def snapshot(rig, plant, ctrl) -> str:
    """What each side saw, for a failure message: the plant's and the controller's last
    /diagnostics, the graph as the probe sees it, the shared-memory ports of both processes."""
    dp, dc = rig.probe.last_diag(PLANT), rig.probe.last_diag(CTRL)
    g = {f"{t}:{n}": (rig.probe.readers(t, n), rig.probe.writers(t, n))
         for t, n in (("/joint_states", CTRL), ("/flexarm/effort_command", CTRL),
                      ("/joint_states", PLANT), ("/flexarm/effort_command", PLANT))}
    return (f"plant {dp and {k: dp[2].get(k) for k in PLANT_KEYS}}; controller "
            f"{dc and (dc[1], {k: dc[2].get(k) for k in CTRL_KEYS})}; graph (readers, writers) "
            f"{g}; shm plant {shm_ports(plant.pid)} controller {shm_ports(ctrl.pid)}")


def timeline(rig, js, des, t_start) -> str:
    """Seconds from the controller's start to: its first /diagnostics at the probe, the plant's
    first nonzero torque after zero (the plant obeying it), the probe's first desired_state."""
    def first(items, pred=lambda data: True):
        return next((round((t - t_start) * 1e-9, 3) for t, data in items
                     if t > t_start and pred(data)), None)
    h = rig.probe.diag.get("/" + CTRL, [])
    d = next((round((t - t_start) * 1e-9, 3) for t, *_ in h if t > t_start), None)
    zero = [False]                        # the dead controller's ramp ends first

    def new_torque(data) -> bool:
        nonzero = any(cdr.decode_joint_state(data).effort)
        zero[0] |= not nonzero
        return zero[0] and nonzero
    torque = first(js, new_torque)
    return f"controller diag {d}, plant torque {torque}, probe desired_state {first(des)}"


def dds_threads_fifo(priority: int, tids=None) -> list:
    """SCHED_FIFO at ``priority`` for the Fast DDS threads of this process (named ``dds.*``:
    shared-memory and UDP receivers, events; not the asynchronous writer, which polls a mutex:
    node_support.NORMAL_THREADS), or back to normal scheduling for ``tids`` with
    ``priority`` 0; returns the thread ids changed. As the recorder beside real-time nodes
    (launcher.recorder_priority): one below the nodes, so neither the machine's ordinary
    processes nor the nodes' own load starve the probe's reception (the Python thread that
    takes the samples stays at normal priority; the readers' deep history holds them)."""
    changed = []
    for tid in tids if tids is not None else [int(t) for t in os.listdir("/proc/self/task")]:
        try:
            name = node_support.thread_name(tid)
            if tids is None and (not name.startswith("dds.")
                                 or name.startswith(node_support.NORMAL_THREADS)):
                continue
            os.sched_setscheduler(tid, os.SCHED_FIFO if priority else os.SCHED_OTHER,
                                  os.sched_param(priority))
            changed.append(tid)
        except OSError:               # gone, or not permitted (then normal scheduling)
            pass
    return changed


def probe_qos():
    """The probe's readers of joint_states and desired_state: best effort, PROBE_DEPTH deep.
    The probe only samples the streams; a reliable reader in the (normal-priority) test process
    starved for a second or two by the SCHED_FIFO nodes and the machine's load loses samples in
    the transport (its shared-memory port overflows), then delivers nothing newer until the
    writer's next heartbeat repairs the gap (Fast DDS: every 3 s), and the repair bursts overflow
    the port again: measured here, 0 joint_states and 0 desired_state for 10 s while the plant
    obeyed the controller (a best-effort reader in its place: ~500 of each per second)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=PROBE_DEPTH,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


class Decoded:
    """The samples of a probe's store received after ``since_ns`` (time.time_ns), by stamp,
    decoded as they arrive (each message once). By receipt, not by stamp: a real-time plant's
    stamps fall behind the wall clock by the time it slipped in stalls (tick.TickClock.stamp),
    minutes after a long run on the loaded machine."""

    def __init__(self, store: list, since_ns: int):
        self.store, self.since_ns, self.n, self.by_stamp = store, since_ns, 0, {}

    def update(self) -> dict:
        for t, data in self.store[self.n:]:
            if t > self.since_ns:
                rec = cdr.decode_joint_state(data)
                self.by_stamp[rec.stamp_ns] = rec
        self.n = len(self.store)
        return self.by_stamp


def test_controller_restarted_20_times_into_a_running_plant(installed, users_transport,
                                                            ros_domain_id, tmp_path):
    settle = settle_s(load_scenario(SCENARIO))
    rig = Rig(tmp_path, ros_domain_id, scenario=SCENARIO, duration=3600.0, rate=RT_RATE,
              plant={**SCHED, "min_subscribers": 0}, controller=SCHED)
    fifo = []
    try:
        rig.probe.watch_diagnostics()
        js = rig.probe.watch("js", "joint_states", qos=probe_qos())
        des = rig.probe.watch("des", "desired_state", qos=probe_qos())
        fifo = dds_threads_fifo(SCHED["sched_priority"] - 1)
        # a first start compiles the controller's kernels into the install space's numba cache
        # (measured: over 90 s on the loaded machine); that is a first start, not a restart
        warm = rig.start_controller()
        rig.probe.spin_until(lambda: rig.probe.last_diag(CTRL) is not None or not warm.alive(),
                             COMPILE_WAIT, "the controller's first start (compiling)")
        assert warm.alive(), warm.text()
        warm.kill9()
        plant = rig.start_plant()
        rig.probe.spin_until(lambda: plant_counter(rig, "sample") > 0 or not plant.alive(),
                             WAIT, "the plant running")
        assert plant.alive(), plant.text()
        report, errors = [], []
        for i in range(RESTARTS):
            accepted0 = plant_counter(rig, "accepted_commands")
            t_start = time.time_ns()
            ctrl = rig.start_controller()

            def tracking():
                if not ctrl.alive():
                    raise AssertionError(f"controller {i} exited:\n{ctrl.text()[-3000:]}")
                if not plant.alive():
                    raise AssertionError(f"the plant exited:\n{plant.text()[-3000:]}")
                d = rig.probe.last_diag(PLANT)
                return (d is not None and int(d[2]["accepted_commands"]) > accepted0 + rt_samples(1.5)
                        and d[2]["in_timeout"] == "False")
            try:
                took = rig.probe.spin_until(tracking, WAIT, f"restart {i}: the plant obeying")
            except TimeoutError as exc:
                raise AssertionError(f"{exc} (restarts before it: {report}); "
                                     f"{timeline(rig, js, des, t_start)}; "
                                     f"{snapshot(rig, plant, ctrl)}; controller "
                                     f"log:\n{ctrl.text()[-3000:]}") from None
            # the commands reach the arm: nonzero torque in joint_states, theta follows the
            # new controller's theta_d, judged on half a second of samples of both streams
            # received once the error of the restart has had time to decay (settle_s)
            try:
                rig.probe.spin_until(lambda: not (ctrl.alive() and plant.alive()), settle)
            except TimeoutError:
                pass                                      # both ran through it: go on
            assert ctrl.alive() and plant.alive(), f"{i}: {ctrl.text()[-3000:]}"
            t_obeying = time.time_ns()
            states, desired = Decoded(js, t_obeying), Decoded(des, t_obeying)
            try:
                rig.probe.spin_until(
                    lambda: len(states.update().keys() & desired.update().keys())
                    >= rt_samples(0.5),
                    WAIT, f"restart {i}: the probe receiving {rt_samples(0.5)} samples of "
                          "joint_states and desired_state")
            except TimeoutError as exc:
                raise AssertionError(f"{exc}: {len(states.by_stamp)} states, "
                                     f"{len(desired.by_stamp)} desired; "
                                     f"{timeline(rig, js, des, t_start)}; "
                                     f"{snapshot(rig, plant, ctrl)}") from None
            common = sorted(states.by_stamp.keys() & desired.by_stamp.keys())[-rt_samples(0.5):]
            efforts = np.array([states.by_stamp[s].effort for s in common])
            assert np.mean(np.abs(efforts).max(axis=1) > 0) > 0.9, \
                f"{i}: {snapshot(rig, plant, ctrl)}"
            errs = np.array([np.abs(np.asarray(states.by_stamp[s].position)
                                    - np.asarray(desired.by_stamp[s].position)[:2]).max()
                             for s in common])
            err = float(errs.max())
            # a failure says whether the error was still settling (falling across the window)
            # or the loop was degraded throughout, and what the controller logged
            assert err < TRACK_TOL, (f"{i}: {err} rad; |theta - theta_d| across the window "
                               f"{np.round(errs[::max(1, len(errs) // 10)], 3).tolist()}; "
                               f"{timeline(rig, js, des, t_start)}; "
                               f"{snapshot(rig, plant, ctrl)}; controller "
                               f"log:\n{ctrl.text()[-3000:]}")
            report.append(round(took, 1))
            errors.append(round(float(err), 3))
            print(f"restart {i}: {took:.1f} s; {timeline(rig, js, des, t_start)}; "
                  f"max |theta - theta_d| {err:.3f} rad", flush=True)
            timeouts0 = plant_counter(rig, "command_timeouts")
            ctrl.kill9()                                  # SIGKILL: nothing cleaned up
            try:
                rig.probe.spin_until(lambda: plant_counter(rig, "command_timeouts") > timeouts0,
                                     WAIT, f"restart {i}: the plant timing out the dead "
                                           "controller")
            except TimeoutError as exc:
                raise AssertionError(f"{exc}; {snapshot(rig, plant, ctrl)}") from None
            del js[:], des[:]                             # bounded memory over 20 rounds
        print(f"seconds from start to tracking, per restart: {report}")
        print(f"max |theta - theta_d| over the checked samples, per restart (rad): {errors}")
        assert plant.alive()
        assert plant.stop(signal.SIGINT, 60.0) == 0, plant.text()
        assert "Traceback" not in plant.text()
    finally:
        rig.close()
        dds_threads_fifo(0, fifo)
