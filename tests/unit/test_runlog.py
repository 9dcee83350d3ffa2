"""Row assembly of run.csv from messages (flexarm_tools.recording.runlog), without ROS."""
from __future__ import annotations

import numpy as np

from flexarm_msgs_cfg import cdr
from flexarm_msgs_cfg.robot import COORD_NAMES, JOINT_NAMES, MODE_NAMES
from flexarm_tools.recording import runlog
from flexarm_tools.sim.simulation import COL, NCOL

E = np.empty(0)
P = 1_000_000  # 1 kHz


def _records(k, scale=1.0):
    s = k * P
    x = (np.arange(12) + 100 * k) * scale
    return [
        runlog.Record("joint_states", s, JOINT_NAMES, x[0:2], x[6:8], np.array([7.0, 8.0])),
        runlog.Record("/flexarm/elastic_states", s, MODE_NAMES, x[2:6], x[8:12], E),
        runlog.Record("desired_state", s, COORD_NAMES, x[:6] + 0.5, x[6:] + 0.25, E),
        runlog.Record("/flexarm/effort_command", s, JOINT_NAMES, E, E, np.array([k, -k], float)),
    ]


def test_rows_columns_and_order():
    recs = [r for k in (2, 0, 1) for r in _records(k)]        # out of order
    log, rep = runlog.rows_from_messages(recs, P)
    assert log.shape == (3, NCOL) and rep["rows"] == 3
    np.testing.assert_array_equal(log[:, 0], [0.0, 1e-3, 2e-3])
    r = log[1]
    np.testing.assert_array_equal(r[COL["theta1"]:COL["theta2"] + 1], [100.0, 101.0])
    np.testing.assert_array_equal(r[COL["delta11"]:COL["delta22"] + 1], [102, 103, 104, 105])
    np.testing.assert_array_equal(r[COL["dtheta1"]:COL["ddelta22"] + 1], np.arange(106, 112))
    np.testing.assert_array_equal(r[COL["theta_d1"]:COL["delta_d22"] + 1], np.arange(100, 106) + .5)
    np.testing.assert_array_equal(r[COL["tau1"]:COL["tau2"] + 1], [1.0, -1.0])
    np.testing.assert_array_equal(r[COL["dtheta_d1"]:], np.arange(106, 112) + 0.25)


def test_duplicates_conflicts_incomplete_and_thinning():
    recs = [r for k in range(10) for r in _records(k)]
    recs += _records(3)                                       # re-published: duplicates
    recs += [_records(4, scale=2.0)[0]]                       # same stamp, other values
    recs = [r for r in recs if not (r.topic == "desired_state" and r.stamp_ns == 7 * P)]
    log, rep = runlog.rows_from_messages(recs, P)
    assert rep["rows"] == 9 and rep["incomplete"]["desired_state"] == 1
    assert rep["duplicates"]["joint_states"] == 1 and rep["conflicts"]["joint_states"] == 1
    assert log[4, COL["theta1"]] == 400.0                     # the first one kept
    assert runlog.gaps(log, 1e-3) == 1
    log3, _ = runlog.rows_from_messages(recs, P, log_every=3)
    np.testing.assert_array_equal(np.round(log3[:, 0] / 1e-3), [0, 3, 6, 9])


def test_origin_and_names_in_other_order():
    t0 = 1_700_000_000_123_456_789
    recs = []
    for k in range(3):
        for r in _records(k):
            recs.append(r._replace(stamp_ns=r.stamp_ns + t0))
    j = recs[0]
    recs[0] = j._replace(names=("joint2", "joint1"), position=j.position[::-1],
                         velocity=j.velocity[::-1], effort=j.effort[::-1])
    log, rep = runlog.rows_from_messages(recs, P, origin_ns=None)
    assert rep["origin_ns"] == t0
    np.testing.assert_array_equal(log[:, 0], [0.0, 1e-3, 2e-3])
    assert log[0, COL["theta1"]] == 0.0 and log[0, COL["theta2"]] == 1.0


def test_record_from_cdr_roundtrip():
    codec = cdr.JointStateCodec(COORD_NAMES, ("position", "velocity"))
    b = codec.encode(5 * P, position=np.arange(6.0), velocity=np.arange(6.0) + 10)
    rec = runlog.record_from_cdr("/flexarm/desired_state", b)
    assert rec.stamp_ns == 5 * P and rec.names == COORD_NAMES
    np.testing.assert_array_equal(rec.velocity, np.arange(6.0) + 10)


def test_realtime_rows_without_a_command_are_kept_and_marked(tmp_path):
    """Issue 12 item 9: the controller silent for samples 3..5: every state sample gives a row,
    command_fresh says which had a command; tau = the torque the plant applied over the next
    period (its next joint_states effort), the desired state is the last one sent."""
    from flexarm_tools.recording import runfiles
    t0 = 1_700_000_000_000_000_000
    recs = []
    for k in range(8):
        for r in _records(k):
            r = r._replace(stamp_ns=r.stamp_ns + t0)
            if r.topic == "joint_states":     # the applied torque over the period ending at k
                r = r._replace(effort=np.array([0.0, 0.0]) if 4 <= k <= 6 else
                               np.array([k - 1.0, 1.0 - k]))
            if 3 <= k <= 5 and r.topic in ("desired_state", "/flexarm/effort_command"):
                continue
            recs.append(r)
    log, rep = runlog.rows_from_messages(recs, P, origin_ns=None, command_fresh=True)
    assert rep["rows"] == 8 and rep["unanswered"] == 3
    fresh = log[:, NCOL]
    np.testing.assert_array_equal(fresh, [1, 1, 1, 0, 0, 0, 1, 1])
    tau = log[:, COL["tau1"]:COL["tau2"] + 1]
    np.testing.assert_array_equal(tau[[0, 1, 2, 6, 7], 0], [0, 1, 2, 6, 7])   # commands
    np.testing.assert_array_equal(tau[3:6], np.zeros((3, 2)))    # applied: zero (timeout)
    q_d = log[:, COL["theta_d1"]:COL["delta_d22"] + 1]
    np.testing.assert_array_equal(q_d[3:6], np.repeat(q_d[2:3], 3, axis=0))  # last one sent
    # lock-step rule (command_fresh=False) leaves them out, as before
    strict, _ = runlog.rows_from_messages(recs, P, origin_ns=None)
    assert len(strict) == 5 and strict.shape[1] == NCOL
    runfiles.write_csv(tmp_path / "run.csv", log)
    header, data = runfiles.read_csv(tmp_path / "run.csv")
    assert header[-1] == "command_fresh" and data[:, -1].tolist() == fresh.tolist()
    assert (tmp_path / "run.csv").read_text().splitlines()[4].endswith(",0")


def test_multirate_rows_between_answers_get_theta_d_of_their_time():
    """A multi-rate run (answer_every = 2: the controller answers every 2nd state) with the
    controller silent from sample 5 to 9: between two answers 2 periods apart theta_d and
    theta_d' are the trajectory's at the row's time (interpolated; sin(w t) with w = 20 rad/s:
    within w^2 (2 P)^2 / 8 of it, what the offline loop logs at every driver tick), delta_d and
    delta_d' the last ones sent (the controller's state, held); a longer gap (a stop) and the
    rows after the last answer keep the last desired state sent, as single-rate."""
    w = 20.0
    answered = (0, 2, 4, 10)

    def desired(k):
        t = k * P * 1e-9
        pos = np.r_[np.sin(w * t), 2 * np.cos(w * t), [0.1 * k] * 4]
        vel = np.r_[w * np.cos(w * t), -2 * w * np.sin(w * t), [0.01 * k] * 4]
        return pos, vel
    recs = []
    for k in range(12):
        for r in _records(k):
            if r.topic == "desired_state":
                r = r._replace(position=desired(k)[0], velocity=desired(k)[1])
            if k not in answered and r.topic in ("desired_state", "/flexarm/effort_command"):
                continue
            recs.append(r)
    log, rep = runlog.rows_from_messages(recs, P, command_fresh=True, answer_every=2)
    assert rep["rows"] == 12 and rep["unanswered"] == 8
    np.testing.assert_array_equal(log[:, NCOL], [k in answered for k in range(12)])
    th_d = np.r_[COL["theta_d1"]:COL["theta_d2"] + 1, COL["dtheta_d1"]:COL["dtheta_d2"] + 1]
    de_d = np.r_[COL["delta_d11"]:COL["delta_d22"] + 1, COL["ddelta_d11"]:COL["ddelta_d22"] + 1]

    def exact(k):
        pos, vel = desired(k)
        return np.r_[pos[:2], vel[:2]]
    # linear interpolation over h = 2 P: within max|f''| h^2 / 8 per column
    bound = np.array([w ** 2, 2 * w ** 2, w ** 3, 2 * w ** 3]) * (2 * P * 1e-9) ** 2 / 8
    for k in (1, 3):                                        # between answers 2 periods apart
        assert np.all(np.abs(log[k, th_d] - exact(k)) <= bound)
        assert np.abs(log[k, th_d[0]] - log[k - 1, th_d[0]]) > 10 * bound[0]   # not the held one
        np.testing.assert_array_equal(log[k, de_d], log[k - 1, de_d])        # held
    for k in (5, 6, 7, 8, 9, 11):                           # a stop, and after the last answer
        last = 4 if k < 10 else 10
        np.testing.assert_array_equal(log[k, th_d], log[last, th_d])
        np.testing.assert_array_equal(log[k, de_d], log[last, de_d])
    for k in answered:                                      # answered rows: what was sent
        np.testing.assert_array_equal(log[k, th_d], exact(k))
    # single-rate (the default): the held desired state everywhere, as before
    single, _ = runlog.rows_from_messages(recs, P, command_fresh=True)
    np.testing.assert_array_equal(single[1, th_d], single[0, th_d])


def _estimate_records(k, x, cov):
    """The estimator node's three messages of sample k (through their CDR, as recorded)."""
    s = k * P
    js = cdr.encode_joint_state(s, JOINT_NAMES, x[0:2], x[6:8], [0.0, 0.0])
    es = cdr.encode_joint_state(s, MODE_NAMES, x[2:6], x[8:12])
    cv = cdr.CovarianceCodec(12).encode(s, cov)
    return [runlog.record_from_cdr(k_, d) for k_, d in (("estimate_joint_states", js),
                                                         ("estimate_elastic_states", es),
                                                         ("estimate_covariance", cv))]


def test_covariance_carries_its_stamp():
    cov = np.arange(144.0).reshape(12, 12) * 1e-3
    for stamp in (0, 7 * P, 1_765_000_000_123_456_789):     # lock-step, real-time clock
        s, Q = cdr.decode_covariance(cdr.CovarianceCodec(12).encode(stamp, cov))
        assert s == stamp
        np.testing.assert_array_equal(Q, cov)
    dims, off, data = cdr.decode_float64_multiarray(cdr.CovarianceCodec(12).encode(5, cov))
    assert off == 2 and [d[1:] for d in dims] == [(12, 144), (12, 12)]   # P where it says
    np.testing.assert_array_equal(data[off:], cov.ravel())


def test_estimate_columns_paired_by_stamp_nan_where_missing(tmp_path):
    """The estimate columns (observed_loop.ESTIMATE_COLUMNS) of each row come from the
    estimate messages with the row's stamp; a sample whose estimate is missing gets NaN and
    the later rows keep their own (no shift)."""
    from flexarm_tools.sim.observed_loop import ESTIMATE_COLUMNS, OBSERVED_COLUMNS
    recs = []
    for k in range(5):
        recs += _records(k)
        x_hat = np.arange(12) + 1000.0 * k
        cov = np.diag(np.arange(1.0, 13.0) * (k + 1)) ** 2    # sigma_i = (i + 1) (k + 1)
        est = _estimate_records(k, x_hat, cov)
        if k == 2:
            est = [est[0], est[2]]         # its elastic estimate lost
        recs += est[::-1]                  # any arrival order
    log, rep = runlog.rows_from_messages(recs, P, estimates=True)
    assert log.shape == (5, len(OBSERVED_COLUMNS))
    c = {n: i for i, n in enumerate(OBSERVED_COLUMNS)}
    for k in (0, 1, 3, 4):
        row = log[k]
        np.testing.assert_array_equal(row[c["theta1_hat"]:c["ddelta22_hat"] + 1],
                                      np.arange(12) + 1000.0 * k)
        np.testing.assert_array_equal(row[[c["delta11_std"], c["ddelta22_std"]]],
                                      [3.0 * (k + 1), 12.0 * (k + 1)])
        np.testing.assert_array_equal(row[1:13], np.arange(12) + 100 * k)   # true state kept
    assert np.isnan(log[2, c["delta11_hat"]:c["delta22_hat"] + 1]).all()
    assert rep["estimates"]["rows_without_estimate"] == 1
    # without estimates=True, the same records give the usual rows only
    plain, _ = runlog.rows_from_messages(recs, P)
    np.testing.assert_array_equal(plain, log[:, :NCOL])
    # run.csv: usual columns, the estimate columns, (real time) command_fresh last
    rt, _ = runlog.rows_from_messages(recs, P, command_fresh=True, estimates=True)
    assert rt.shape[1] == len(OBSERVED_COLUMNS) + 1
    from flexarm_tools.recording import runfiles
    from flexarm_tools.sim.simulation import CSV_COLUMNS
    runfiles.write_csv(tmp_path / "run.csv", rt, ESTIMATE_COLUMNS)
    header, data = runfiles.read_csv(tmp_path / "run.csv")
    assert header == list(CSV_COLUMNS) + list(ESTIMATE_COLUMNS) + ["command_fresh"]
    np.testing.assert_array_equal(data[:, -1], 1.0)
    assert np.isnan(data[2, len(CSV_COLUMNS) + 2])


def test_thinned_multirate_rows_are_the_unthinned_ones():
    """--log-rate keeps every log_every-th state of a multi-rate run: the kept rows are those of
    the full log (fresh flag, last desired state, theta_d interpolated between answers), also
    when the controller answers the states the thinning drops (odd k, log_every 2)."""
    recs = [r for k in range(12) for r in _records(k)
            if k % 2 == 1 or r.topic not in ("desired_state", "/flexarm/effort_command")]
    full, _ = runlog.rows_from_messages(recs, P, command_fresh=True, answer_every=2)
    thin, rep = runlog.rows_from_messages(recs, P, log_every=2, command_fresh=True,
                                          answer_every=2)
    assert rep["rows"] == 6 and rep["unanswered"] == 6
    np.testing.assert_array_equal(thin, full[::2])
    assert not np.isnan(thin[1:, COL["theta_d1"]]).any()     # k = 2, 4, ...: between answers
