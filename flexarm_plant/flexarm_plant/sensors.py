"""The simulated arm's sensors (issue 9): raw measurements with noise, bias, quantization, their
own sample rates and a fixed latency, from the true state. ROS-free.

The sensor file (`flexarm_msgs_cfg.sensor_config`) gives the channels; each is y = c . x + offset +
bias + noise, then quantized. The channels of a group are sampled together (one message per group
and sample, as a real sensor sends them). A group is due at its nominal sample times
t0 + k / rate and is read at the first call at or after that time (so a sensor faster than the
loop that reads it delivers its newest sample once per loop sample); its stamp is the time of the
call (when the arm was in the state measured), its arrival the stamp plus the latency. The
random numbers come from one seeded generator, so a run repeats exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flexarm_msgs_cfg.robot import RobotModel
from flexarm_msgs_cfg.sensor_config import GROUPS, SensorConfig, group_clocks


@dataclass
class SensorSample:
    """One group's reading: ``values[k]`` is channel ``channels[k]`` (indices into the model's
    channel list), measured at ``stamp_ns``, available from ``arrival_ns``."""

    group: str
    stamp_ns: int
    arrival_ns: int
    channels: np.ndarray
    values: np.ndarray


class SensorModel:
    """Turns the true state into sensor samples (see module docstring)."""

    def __init__(self, config: SensorConfig, model: RobotModel, seed: int | None = None):
        self.config = config
        self.channels = config.channels(model)
        self.seed = config.seed if seed is None else int(seed)
        self.C = np.array([c.c for c in self.channels])
        self._groups = []
        for g in GROUPS:
            idx = np.array([k for k, c in enumerate(self.channels) if c.group == g], np.int64)
            if idx.size:
                ch = self.channels[idx[0]]
                period = 0 if math.isinf(ch.rate_hz) else ch.period_ns
                noise = np.array([self.channels[k].noise for k in idx])
                # the group's rows of C and whether it is noisy, once (the plant node reads
                # the sensors at every tick)
                self._groups.append((g, idx, period, ch.latency_ns,
                                     np.array([self.channels[k].offset + self.channels[k].bias
                                               for k in idx]),
                                     noise, ch.quantum, np.ascontiguousarray(self.C[idx]),
                                     bool(noise.any())))
        self.reset(0)

    def reset(self, t0_ns: int) -> None:
        self.rng = np.random.default_rng(self.seed)
        clocks = group_clocks(self.channels, t0_ns)
        self._clocks = [clocks[g[0]] for g in self._groups]

    def sample(self, t_ns: int, x: np.ndarray) -> list[SensorSample]:
        """The groups due at ``t_ns``, measured on the true state ``x`` (12)."""
        out = []
        for gi, (g, idx, period, latency, shift, noise, quantum, Cg, noisy) in \
                enumerate(self._groups):
            if not self._clocks[gi].due(t_ns):
                continue
            y = Cg @ x + shift
            if noisy:
                y = y + noise * self.rng.standard_normal(idx.size)
            if quantum > 0:
                y = quantum * np.round(y / quantum)
            out.append(SensorSample(g, int(t_ns), int(t_ns) + latency, idx, y))
        return out


class DelayLine:
    """Sensor samples in transit: released once the clock reaches their arrival time."""

    def __init__(self):
        self._pending: list[SensorSample] = []

    def push(self, samples) -> None:
        self._pending.extend(samples)

    def pop_arrived(self, now_ns: int) -> list[SensorSample]:
        ready = [s for s in self._pending if s.arrival_ns <= now_ns]
        if ready:
            self._pending = [s for s in self._pending if s.arrival_ns > now_ns]
        return ready

    def __len__(self) -> int:
        return len(self._pending)


class SensorStream:
    """Sensors plus their delay line, for a driver that publishes what has arrived by each
    sample: ``due(t_ns, x)`` reads the sensors on the state at t_ns and returns every sample
    whose arrival time is at or before t_ns (the plant node in sensor mode)."""

    def __init__(self, config: SensorConfig, model: RobotModel, seed: int | None = None):
        self.model = SensorModel(config, model, seed)
        self.channels = self.model.channels
        self.line = DelayLine()

    def reset(self, t0_ns: int) -> None:
        self.model.reset(t0_ns)
        self.line = DelayLine()

    def due(self, t_ns: int, x) -> list[SensorSample]:
        self.line.push(self.model.sample(t_ns, x))
        return self.line.pop_arrived(t_ns)
