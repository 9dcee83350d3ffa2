"""Rows of run.csv from the messages of a ROS run (lock-step or real-time).

One function, `rows_from_messages`, turns decoded messages into the rows of
flexarm_tools.sim.simulation.COLUMNS with the offline simulator's convention: the row at t holds the
state measured at t (joint_states + elastic_states stamped t), the desired state used at t
(desired_state stamped t) and the torque applied from t (effort_command stamped t). It takes plain
`Record` tuples, so the same code serves the run launcher's in-process logger, an MCAP file
(`records_from_mcap`, i.e. `reader.records`) or anything else that yields (topic, stamp, names,
values); the pairing by stamp is `reader.pair_by_stamp`.

Lock-step (``command_fresh=False``): a stamp some topic lacks gives no row (and is reported as
incomplete). Real time (``command_fresh=True``): every state sample (joint_states +
elastic_states) gives a row, and the flag ``command_fresh`` (1/0, the last column of a real-time
run.csv) says whether a command answered it. Where none did (the controller stopped, late or
restarting) the row is kept and marked 0: tau is the torque the plant applied over the period
from that sample (its next joint_states effort: zero after command_timeout, the held command
before; the sample's own for the last row), and the desired columns repeat the last desired
state the controller sent (the first one, before any). A multi-rate run (``answer_every`` m > 1:
the controller answers every m-th state, scripts/run --controller-rate) leaves m - 1 states of
every m unanswered by design; there theta_d and theta_d' of a row between two answered rows at
most m periods apart are interpolated linearly in t between theta_d of those two (what the
offline loop logs, the trajectory at every driver tick: `command_path`, to within
|theta_d''| (m period)^2 / 8, 2e-6 rad for paper-3.2-sine at 100 Hz; repeating the held
theta_d would add |theta_d'| x up to m - 1 periods of lag to the theta error of those rows),
while delta_d and delta_d' repeat the last ones sent (the controller's state, held, as offline).

With ``estimates=True`` (scripts/run --sensors) the estimator node's messages
(`reader.ESTIMATE_TOPICS`) give the columns `observed_loop.ESTIMATE_COLUMNS` of each row,
paired with its state sample by stamp (the estimate the controller used at t is stamped t, as
the offline loop on estimates logs it): x_hat from the estimate JointStates and the σ of δ and
δ' from the covariance's diagonal. A row whose stamp has no estimate message (real time: the
estimator was late or a message lost) gets NaN there, never a neighbour's estimate.
"""
from __future__ import annotations

import numpy as np

from flexarm_msgs_cfg import cdr
from flexarm_msgs_cfg.robot import JOINT_NAMES, MODE_NAMES, N

from .reader import (ESTIMATE_TOPICS, FRESH_COLUMN, ROW_TOPICS, Record,  # noqa: F401
                     estimate_key, pair_by_stamp, record_from_cdr,
                     records as records_from_mcap, topic_key)
from ..sim.observed_loop import STD_INDEX
from ..sim.simulation import NCOL

# the estimate columns (observed_loop.ESTIMATE_COLUMNS): x_hat (12), then the σ of the delta and
# delta' entries of x = [theta, delta, theta', delta'] (8)
N_ESTIMATE = 4 * N - 4

# (key, field) -> columns of the row
_FILL = {
    "joint_states": (("position", slice(1, 3)), ("velocity", slice(7, 9))),
    "elastic_states": (("position", slice(3, 7)), ("velocity", slice(9, 13))),
    "desired_state": (("position", slice(13, 19)), ("velocity", slice(21, 27))),
    "effort_command": (("effort", slice(19, 21)),),
}
_REQUIRED = {k: tuple(f for f, _ in fill) for k, fill in _FILL.items()}


def rows_from_messages(records, period_ns: int, log_every: int = 1,
                       origin_ns: int | None = 0, command_fresh: bool = False,
                       estimates: bool = False, answer_every: int = 1
                       ) -> tuple[np.ndarray, dict]:
    """Rows (n, len(simulation.COLUMNS)) sorted by time, and a report.

    ``period_ns``: the control period; ``log_every``: keep the samples k with k % log_every == 0
    (k = (stamp - origin) / period, as scripts/simulate --log-rate); ``origin_ns``: the stamp of
    t = 0 (0 in lock-step; None = the earliest stamp seen, for real-time runs). The t column is
    (stamp - origin) * 1e-9, computed in integer ns like the nodes and the offline simulator.
    ``command_fresh``: keep the state samples no command answered (real time; see the module
    docstring); the log then has one more column, the 0/1 flag `FRESH_COLUMN` (its last),
    which `runfiles.write_csv` writes as the last column of run.csv.
    ``estimates``: the `N_ESTIMATE` estimate columns (module docstring) follow the NCOL usual
    ones (before the flag), the layout of `observed_loop.OBSERVED_COLUMNS`; the records of
    `reader.ESTIMATE_TOPICS` among ``records`` are used (and otherwise ignored).
    ``answer_every``: the controller answers every m-th state (multi-rate, with
    ``command_fresh``): theta_d of the rows between answers as the module docstring says.
    """
    records = list(records)
    est = [r for r in records if estimate_key(r.topic)] if estimates else []
    if est:
        records = [r for r in records if not estimate_key(r.topic)]
    smp = pair_by_stamp(records, _REQUIRED)
    report = dict(smp.report)
    stamps = smp.stamps
    if origin_ns is None:
        origin_ns = int(stamps[0]) if len(stamps) else 0
    report["origin_ns"] = int(origin_ns)
    state = smp.where("joint_states", "elastic_states")
    answered = smp.where("desired_state", "effort_command")
    rows = state if command_fresh else state & answered
    k, rem = np.divmod(stamps - origin_ns, period_ns)
    report["off_grid"] = int(np.count_nonzero(rows & (rem != 0)))
    keep = np.flatnonzero(rows)
    width = NCOL + (N_ESTIMATE if estimates else 0)
    log = np.full((len(keep), width + int(command_fresh)), np.nan)
    log[:, 0] = (stamps[keep] - origin_ns) * 1e-9
    for key, fill in _FILL.items():
        for f, cols in fill:
            log[:, cols] = smp.values[key][f][keep]
    if command_fresh:
        # over every state sample, before thinning: the last answer and the interpolation
        # span are those of the run, not of the rows kept
        fresh = answered[keep]
        _fill_unanswered(log, fresh, smp, keep, state)
        if answer_every > 1:
            _interpolate_theta_d(log, fresh, stamps[keep], answer_every * period_ns)
        log[:, width] = fresh
    if log_every != 1:
        thin = (rem[keep] == 0) & (k[keep] % log_every == 0)
        keep, log = keep[thin], log[thin]
    if estimates:
        log[:, NCOL:width], report["estimates"] = estimate_columns(est, stamps[keep])
    if command_fresh:
        report["unanswered"] = int(np.count_nonzero(log[:, width] == 0))
    report["rows"] = len(keep)
    if len(keep):
        report["first_stamp_ns"], report["last_stamp_ns"] = int(stamps[keep[0]]), \
            int(stamps[keep[-1]])
    return log, report


def estimate_columns(records, stamps) -> tuple[np.ndarray, dict]:
    """(len(stamps), `N_ESTIMATE`) estimate columns of the state samples ``stamps`` from the
    records of `reader.ESTIMATE_TOPICS` (module docstring; NaN where a topic has no message of
    the stamp or it cannot be read), and a report: messages per topic, undecodable ones,
    duplicate stamps (the first message is kept) and the rows without a complete estimate."""
    by = {k: {} for k in ESTIMATE_TOPICS}
    rep = {"messages": dict.fromkeys(ESTIMATE_TOPICS, 0), "duplicates": 0, "undecodable": 0}
    for r in records:
        k = estimate_key(r.topic)
        rep["messages"][k] += 1
        if r.stamp_ns in by[k]:
            rep["duplicates"] += 1
        else:
            by[k][r.stamp_ns] = r
    out = np.full((len(stamps), N_ESTIMATE), np.nan)
    js, es, cov = (by[k] for k in ESTIMATE_TOPICS)
    for i, s in enumerate(np.asarray(stamps).tolist()):
        row = np.full(N_ESTIMATE, np.nan)
        try:
            r = js.get(s)
            if r is not None:
                row[0:2] = cdr.reorder_by_name(r.names, r.position, JOINT_NAMES, "position")
                row[N:N + 2] = cdr.reorder_by_name(r.names, r.velocity, JOINT_NAMES, "velocity")
            r = es.get(s)
            if r is not None:
                row[2:N] = cdr.reorder_by_name(r.names, r.position, MODE_NAMES, "position")
                row[N + 2:2 * N] = cdr.reorder_by_name(r.names, r.velocity, MODE_NAMES,
                                                       "velocity")
        except cdr.CdrError:          # names or lengths that do not fit: the row stays NaN
            rep["undecodable"] += 1
            continue
        r = cov.get(s)
        if r is not None and len(r.position) == 2 * N:
            # as the offline loop writes it (command_path, log_estimate)
            row[2 * N:] = np.sqrt(np.maximum(r.position[STD_INDEX], 0))
        out[i] = row
    rep["rows_without_estimate"] = int(np.count_nonzero(np.isnan(out).any(axis=1)))
    return out, rep


def _fill_unanswered(log, fresh, smp, keep, state) -> None:
    """Rows no command answered: the applied torque and the last desired state (docstring)."""
    if fresh.all():
        return
    states = np.flatnonzero(state)
    applied = smp.values["joint_states"]["effort"]
    nxt = np.searchsorted(states, keep, side="right")      # the next state sample's index
    src = np.where(nxt < len(states), states[np.minimum(nxt, len(states) - 1)], keep)
    tau = applied[src]
    tau = np.where(np.isnan(tau), applied[keep], tau)
    tau = np.where(np.isnan(tau), 0.0, tau)                # a driver that reports no effort
    log[~fresh, 19:21] = tau[~fresh]
    desired = np.r_[13:19, 21:27]
    have = np.flatnonzero(fresh)
    if len(have):
        last = np.maximum.accumulate(np.where(fresh, np.arange(len(fresh)), -1))
        last = np.where(last < 0, have[0], last)
        log[np.ix_(~fresh, desired)] = log[np.ix_(last[~fresh], desired)]


# theta_d and theta_d' (the trajectory's; delta_d, delta_d' are the controller's state)
_THETA_D = np.r_[13:15, 21:23]


def _interpolate_theta_d(log, fresh, stamps, span_ns: int) -> None:
    """Multi-rate rows no command answered: theta_d, theta_d' linear in t between the answered
    rows before and after, where those are at most ``span_ns`` apart (module docstring)."""
    idx = np.arange(len(fresh))
    prev = np.maximum.accumulate(np.where(fresh, idx, -1))
    nxt = np.minimum.accumulate(np.where(fresh, idx, len(fresh))[::-1])[::-1]
    sel = np.flatnonzero(~fresh & (prev >= 0) & (nxt < len(fresh)))
    if not len(sel):
        return
    a, b = prev[sel], nxt[sel]
    sel, a, b = (v[stamps[b] - stamps[a] <= span_ns] for v in (sel, a, b))
    w = ((stamps[sel] - stamps[a]) / (stamps[b] - stamps[a]))[:, None]
    log[np.ix_(sel, _THETA_D)] = (1.0 - w) * log[np.ix_(a, _THETA_D)] \
        + w * log[np.ix_(b, _THETA_D)]


def gaps(log: np.ndarray, period_s: float, log_every: int = 1) -> int:
    """Number of missing samples between consecutive rows (0 for a complete lock-step run)."""
    if len(log) < 2:
        return 0
    steps = np.round(np.diff(log[:, 0]) / (period_s * log_every)).astype(int)
    return int(np.sum(steps - 1))
