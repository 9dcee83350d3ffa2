"""Real-time tick timing of a driver (ROS-free; the plant node drives it with the monotonic clock,
the unit tests with made-up clocks).

`TickClock`: tick k is due at ``base + k * period`` (absolute deadlines, so a late wake-up does not
shift the ticks after it). A tick is *late* when it wakes more than one period after its deadline.
A wake-up more than ``max_lag`` late is a *stall* of the machine (the process was not run): the
clock *rebases* (``base`` moves by the lag, the lost wall time is *slipped*: simulated time falls
behind the wall clock instead of integrating the backlog in a burst with stale commands). The
driver's own clock `local` is monotonic time minus the slipped time: a stall of the whole machine
stalls the simulated arm too, so its commands do not age in it.

`stamp` turns a tick's deadline into a strictly increasing ROS stamp (the instant the simulated
sample is taken). `Histogram` keeps durations in bounded memory; `LatencyTracker` pairs each
state stamp with the command answering it (tick -> command receipt).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np


class Histogram:
    """Durations in 10 us bins up to 1 s (and one overflow bin): percentiles in bounded memory."""

    BINS = 100_000
    WIDTH = 10_000               # ns

    def __init__(self):
        # a list, not a numpy array: `add` runs several times per real-time tick, and a
        # numpy scalar index costs several times a list's
        self.counts = [0] * (self.BINS + 1)
        self.n = 0
        self.total = 0
        self.max = 0

    def add(self, ns: int) -> None:
        ns = int(ns)
        if ns < 0:
            ns = 0
        i = ns // self.WIDTH
        self.counts[i if i < self.BINS else self.BINS] += 1
        self.n += 1
        self.total += ns
        if ns > self.max:
            self.max = ns

    def _cumulative(self) -> np.ndarray:
        return np.cumsum(np.array(self.counts, dtype=np.int64))

    def percentile(self, q: float, cumulative=None) -> float:
        """In ms (bin centre); nan if empty. ``cumulative``: `_cumulative` if already made."""
        if not self.n:
            return float("nan")
        cum = self._cumulative() if cumulative is None else cumulative
        i = int(np.searchsorted(cum, q / 100.0 * self.n))
        return (min(i, self.BINS) + 0.5) * self.WIDTH * 1e-6

    def summary(self) -> dict:
        nan = float("nan")
        cum = self._cumulative() if self.n else None     # once for the three percentiles
        return {"p50": self.percentile(50, cum), "p90": self.percentile(90, cum),
                "p99": self.percentile(99, cum), "max": self.max * 1e-6 if self.n else nan,
                "mean": self.total / self.n * 1e-6 if self.n else nan, "n": self.n}


class TickClock:
    """Deadlines of a periodic driver loop on a monotonic ns clock (see the module docstring)."""

    def __init__(self, period_ns: int, max_lag_ns: int, start_ns: int):
        if not (isinstance(period_ns, int) and period_ns > 0):
            raise ValueError(f"period_ns: must be an integer > 0, got {period_ns!r}")
        if not max_lag_ns > 0:
            raise ValueError(f"max_lag_ns: must be > 0, got {max_lag_ns!r}")
        self.period_ns = period_ns
        self.max_lag_ns = int(max_lag_ns)
        self.base_ns = int(start_ns)          # tick k is due at base_ns + k * period_ns
        self.slipped_ns = 0                   # wall time dropped in stalls, summed
        self.rebases = 0
        self.late = 0                         # ticks woken more than a period late
        self.lateness = Histogram()           # wake-up - deadline of every tick but the first
        self._last_stamp = None

    def deadline(self, k: int) -> int:
        """Monotonic ns at which tick ``k`` is due."""
        return self.base_ns + k * self.period_ns

    def arrive(self, k: int, now_ns: int) -> int:
        """Tick ``k`` woke at ``now_ns``: count its lateness, rebase after a stall; returns the
        tick's deadline (after a rebase: ``now_ns``)."""
        deadline = self.deadline(k)
        lag = now_ns - deadline
        self.lateness.add(lag)
        if lag > self.period_ns:
            self.late += 1
        if lag > self.max_lag_ns:
            # a stall: drop the lost wall time instead of catching up with stale commands
            self.slipped_ns += lag
            self.rebases += 1
            self.base_ns += lag
            deadline = now_ns
        return deadline

    def local(self, mono_ns: int) -> int:
        """The driver's clock: monotonic time minus the time slipped in stalls."""
        return mono_ns - self.slipped_ns

    def stamp(self, deadline_ns: int, mono_now_ns: int, ros_now_ns: int) -> int:
        """The ROS stamp of the tick due at ``deadline_ns``, from a ROS clock reading
        ``ros_now_ns`` taken at monotonic ``mono_now_ns``; strictly increasing.

        The stamp is the simulated arm's time on the ROS time axis (SPEC 8: "sim time in
        simulation"): the ROS time of the tick minus the wall time slipped in stalls, during
        which the simulated arm did not move. Stamped with the wall clock instead, a 20 ms
        stall made theta_d(t) jump 20 ms ahead of an arm that had not moved (a tracking error
        of theta_d' x 20 ms at every stall) and the feedback command's tau_t (t - t0) count
        time the arm never lived."""
        stamp = ros_now_ns - (mono_now_ns - deadline_ns) - self.slipped_ns
        if self._last_stamp is not None and stamp <= self._last_stamp:
            stamp = self._last_stamp + 1
        self._last_stamp = stamp
        return stamp

    def stats(self) -> dict:
        return {"late_ticks": int(self.late), "rebases": int(self.rebases),
                "slipped_s": self.slipped_ns * 1e-9, "wakeup_lateness_ms": self.lateness.summary()}


class LatencyTracker:
    """Latency from a state's tick (and its publication) to the receipt of the command that
    answers it, for the last ``ring`` states (bounded memory)."""

    def __init__(self, ring: int = 4096):
        self.ring = ring
        self.from_tick = Histogram()
        self.from_publish = Histogram()
        self._pending = OrderedDict()         # stamp -> (tick deadline, publication), mono ns

    def published(self, stamp_ns: int, deadline_ns: int, published_ns: int) -> None:
        self._pending[stamp_ns] = (deadline_ns, published_ns)
        if len(self._pending) > self.ring:
            self._pending.popitem(last=False)

    def answered(self, stamp_ns: int, received_ns: int) -> None:
        """A command answering ``stamp_ns`` arrived (each stamp counts once)."""
        t = self._pending.pop(stamp_ns, None)
        if t is not None:
            self.from_tick.add(received_ns - t[0])
            self.from_publish.add(received_ns - t[1])


def run_ticks(clock: TickClock, n: int, *, sleep_until, mono, ros_now, advance, sample,
              stopped=lambda: False, work: Histogram | None = None) -> int:
    """A driver's real-time loop over samples 0 ... n - 1 (the clocks and the work are
    callables, so tests drive it with made-up ones):

    tick k > 0 sleeps until its deadline (``sleep_until(deadline)``), `TickClock.arrive`s at
    ``mono()``, then ``advance(k, now) -> bool`` integrates the period that ends at it (False:
    stop here); every tick then takes sample k, ``sample(k, stamp, deadline, mono_now)``,
    stamped from ``ros_now()``. After the last sample it sleeps one more period (time for the
    answer to it). Returns the number of samples taken (n when complete; fewer after
    ``stopped()`` or a False ``advance``). ``work`` (optional) gets each tick's duration."""
    for k in range(n):
        deadline = clock.deadline(k)
        if k:
            sleep_until(deadline)
        if stopped():
            return k
        now = mono()
        if k:
            deadline = clock.arrive(k, now)
            if not advance(k, now):
                return k
        m = mono()
        sample(k, clock.stamp(deadline, m, ros_now()), deadline, m)
        if work is not None:
            work.add(mono() - now)
    sleep_until(clock.deadline(n))
    return n
