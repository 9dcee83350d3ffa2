"""run.mcap of an offline run: the topics, types and stamps a lock-step ROS run records.

Per control sample k (stamp t_k): /clock, /joint_states (position θ, velocity θ', effort = the
torque applied over the period ending at t_k, zero at k = 0 — the plant node's convention),
/flexarm/elastic_states, /flexarm/desired_state, /flexarm/effort_command (effort τ_k, stamp t_k)
and /effort_controller/commands; every `markers.marker_every`-th sample /flexarm/arm_markers
(the plant node's defaults: 30 Hz, true-size deflections, frame "world"). Serialized with the nodes' own encoders (flexarm_msgs_cfg.cdr,
markers.MarkerArrayCodec),
written with mcap_io.BagWriter (rosbag2 layout); log time = publish time = the stamp (sim time).
A metadata record ``flexarm`` carries the complete scenario (`Scenario.to_dict`), from which
plot and replay rebuild the model and the controller.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from flexarm_msgs_cfg import cdr, contract, markers
from flexarm_msgs_cfg.robot import COORD_NAMES, JOINT_NAMES, MODE_NAMES
from flexarm_msgs_cfg.scenario import Scenario

from .mcap_io import BagWriter
from .reader import scenario_metadata
from ..sim.simulation import COL

# topic key -> (name, type, QoS kind), in the order written per sample
TOPICS = (
    ("clock", "/clock", "rosgraph_msgs/msg/Clock", "clock"),
    ("joint_states", "/" + contract.JOINT_STATES, "sensor_msgs/msg/JointState", "data"),
    ("elastic_states", "/" + contract.ELASTIC_STATES, "sensor_msgs/msg/JointState", "data"),
    ("desired_state", "/" + contract.DESIRED_STATE, "sensor_msgs/msg/JointState", "data"),
    ("effort_command", "/" + contract.EFFORT_COMMAND, "sensor_msgs/msg/JointState", "data"),
    ("effort_controller_commands", "/" + contract.EFFORT_CONTROLLER_COMMANDS,
     "std_msgs/msg/Float64MultiArray", "data"),
    ("arm_markers", "/" + contract.ARM_MARKERS, "visualization_msgs/msg/MarkerArray", "markers"),
)


def run_metadata(scen: Scenario) -> dict:
    """The ``flexarm`` metadata record: the complete scenario (`reader.scenario_metadata`)."""
    return scenario_metadata(scen)


def write_offline_mcap(path: Path, scen: Scenario, log: np.ndarray, period_ns: int) -> dict:
    """Write the rows of ``log`` (columns of simulation.COLUMNS, one row per control sample) as
    a lock-step run would record them. Returns the message count per topic."""
    with OfflineBag(path, scen, period_ns) as bag:
        bag.write_rows(log)
    return bag.counts


class OfflineBag:
    """run.mcap written as the rows arrive (`write_rows`, any number of calls, in order): the
    same messages as one `write_offline_mcap` of all the rows, with only the open chunk in
    memory. `close` writes the summary (counts, start and end times, which BagWriter keeps as
    the messages go); ``counts`` then gives the messages per topic."""

    def __init__(self, path: Path, scen: Scenario, period_ns: int):
        self.period_ns = period_ns
        self.js = cdr.JointStateCodec(JOINT_NAMES, ("position", "velocity", "effort"))
        self.es = cdr.JointStateCodec(MODE_NAMES, ("position", "velocity"))
        self.ds = cdr.JointStateCodec(COORD_NAMES, ("position", "velocity"))
        self.ec = cdr.JointStateCodec(JOINT_NAMES, ("effort",))
        self.fa = cdr.Float64ArrayCodec(2)
        self.every = markers.marker_every(1e9 / period_ns, contract.default("marker_rate"))
        self.model = scen.plant_model() if self.every else None
        self.scale = contract.default("marker_scale")
        self.marker_codec = markers.MarkerArrayCodec(contract.default("marker_frame"))
        self.names = [t[1] for t in TOPICS]
        self.k = 0                          # index of the next sample (markers every n-th)
        self.last_tau = np.zeros(2)         # torque applied over the period ending at the next
        # chunks finished by size only: a chunk's wall-clock age (the live recorder's bound on
        # what a kill loses) would make the file's bytes depend on the machine's speed
        self._bag = BagWriter(path, chunk_interval=None)
        try:
            for _, name, typ, kind in TOPICS:
                self._bag.add_topic(name, typ, contract.qos(kind))
            self._bag.add_metadata("flexarm", run_metadata(scen))
        except BaseException:
            self._bag.abort()
            raise
        self.counts: dict = {}

    def __enter__(self) -> "OfflineBag":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def write_rows(self, log: np.ndarray) -> None:
        """Append the messages of the next rows (consecutive control samples)."""
        if not len(log):
            return
        c, period_ns = COL, self.period_ns
        theta, dtheta = log[:, [c["theta1"], c["theta2"]]], log[:, [c["dtheta1"], c["dtheta2"]]]
        delta = log[:, [c[f"delta{m}"] for m in ("11", "12", "21", "22")]]
        ddelta = log[:, [c[f"ddelta{m}"] for m in ("11", "12", "21", "22")]]
        q_d = log[:, [c["theta_d1"], c["theta_d2"]]
                  + [c[f"delta_d{m}"] for m in ("11", "12", "21", "22")]]
        q_dot_d = log[:, [c["dtheta_d1"], c["dtheta_d2"]]
                      + [c[f"ddelta_d{m}"] for m in ("11", "12", "21", "22")]]
        tau = log[:, [c["tau1"], c["tau2"]]]
        stamps = (np.rint(log[:, 0] * 1e9 / period_ns).astype(np.int64) * period_ns).tolist()
        # torque applied over the period ending at t_k (the previous row's, zero at k = 0)
        applied = np.vstack([self.last_tau[None, :], tau[:-1]])
        self.last_tau = tau[-1].copy()
        names, w, every, k0 = self.names, self._bag.write, self.every, self.k
        js, es, ds, ec, fa = self.js, self.es, self.ds, self.ec, self.fa
        for i, t_ns in enumerate(stamps):
            w(names[0], cdr.encode_clock(t_ns), t_ns, t_ns)
            w(names[1], js.encode(t_ns, position=theta[i], velocity=dtheta[i], effort=applied[i]),
              t_ns, t_ns)
            w(names[2], es.encode(t_ns, position=delta[i], velocity=ddelta[i]), t_ns, t_ns)
            w(names[3], ds.encode(t_ns, position=q_d[i], velocity=q_dot_d[i]), t_ns, t_ns)
            w(names[4], ec.encode(t_ns, effort=tau[i]), t_ns, t_ns)
            w(names[5], fa.encode(tau[i]), t_ns, t_ns)
            if every and (k0 + i) % every == 0:
                q = np.concatenate([theta[i], delta[i]])
                w(names[6], self.marker_codec.encode(self.model, q, t_ns, self.scale), t_ns, t_ns)
        self.k = k0 + len(stamps)

    def close(self) -> None:
        """Finish the file (summary, indexes, the rosbag2 metadata record). Idempotent."""
        self.counts = dict(self._bag.counts)
        self._bag.close()
