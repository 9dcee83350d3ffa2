"""The offline loop: streamed rows equal the in-memory log, memory stays bounded, absurd runs are
refused with the memory or clock they would need."""
import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from flexarm_msgs_cfg.params import ParameterError
from flexarm_msgs_cfg.scenario import load_scenario
from flexarm_tools.sim import simulation
from flexarm_tools.sim.simulation import ROW_BYTES, simulate


def _scenario(duration):
    return load_scenario("paper-3.2-sine").with_overrides(duration=duration, rate_hz=1000,
                                                           discretization="sampled")


@pytest.mark.parametrize("log_every", [1, 7])
def test_streamed_rows_equal_the_in_memory_log(log_every, monkeypatch):
    monkeypatch.setattr(simulation, "CHUNK_ROWS", 400)
    scen = _scenario(2 * 400 * log_every / 1000 + 0.2)   # 2.5 chunks
    ref = simulate(scen, log_every=log_every)
    chunks = []
    res = simulate(scen, log_every=log_every, sink=lambda rows: chunks.append(rows.copy()))
    assert res.log.shape == (0, simulation.NCOL) and res.error == ref.error == ""
    assert len(chunks) == 3 and max(len(c) for c in chunks) == 400
    np.testing.assert_array_equal(np.concatenate(chunks), ref.log)   # bit for bit


def test_streaming_memory_does_not_grow_with_duration(monkeypatch):
    """Peak memory of a streamed run stays near one chunk buffer whatever its length."""
    monkeypatch.setattr(simulation, "CHUNK_ROWS", 2000)
    peaks = []
    for duration in (20.0, 80.0):
        tracemalloc.start()
        simulate(_scenario(duration), sink=lambda rows: None)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    in_memory = 80_001 * ROW_BYTES
    assert peaks[1] < in_memory / 4, peaks
    assert peaks[1] < 1.2 * peaks[0] + (1 << 20), peaks


def _messages(path):
    """(topic, log time, publish time, bytes) of every message of an MCAP, in file order."""
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        return [(c.topic, m.log_time, m.publish_time, m.data)
                for _s, c, m in make_reader(fh).iter_messages(log_time_order=False)]


def _read_everywhere(path) -> int:
    """Messages of ``path``: in log-time order without overlapping chunks, deserialized by
    rosbags and decoded by mcap-ros2-support, both the same number."""
    from mcap_ros2.reader import read_ros2_messages
    from rosbags.highlevel import AnyReader
    from flexarm_tools.recording import reader
    assert reader.order_problems(path) == []
    with AnyReader([Path(path)]) as rd:
        n = sum(1 for conn, _, raw in rd.messages() if rd.deserialize(raw, conn.msgtype))
    assert n == sum(1 for m in read_ros2_messages(str(path)) if m.ros_msg is not None) > 0
    return n


def test_default_run_with_mcap_memory_does_not_grow_with_duration(tmp_path, monkeypatch):
    """scripts/simulate's default (run.csv and run.mcap, every sample): run.mcap is written as
    the rows arrive, so peak memory is the same for a run seven times as long (the summary's
    rows capped at SUMMARY_ROWS, here 1000, as past 226 MB of them; the open chunk of up to
    1 MB, finished by size or by wall-clock age, may differ), and the files are complete, in
    order and readable."""
    pytest.importorskip("mcap_ros2")
    from flexarm_tools.sim import streaming
    monkeypatch.setattr(simulation, "CHUNK_ROWS", 2000)
    monkeypatch.setattr(streaming, "SUMMARY_ROWS", 1000)

    def run(duration, out):
        out.mkdir()
        run = streaming.StreamedRun(out, _scenario(duration), 1, keep_all=True)
        res = simulate(_scenario(duration), sink=run)
        run.finish(res.error)
        assert res.error == ""

    run(0.1, tmp_path / "warm")          # compiled kernels and first imports outside the peaks
    peaks = []
    for duration in (2.0, 14.0):
        tracemalloc.start()
        run(duration, tmp_path / f"d{duration:g}")
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    in_memory = 14_001 * ROW_BYTES        # every row of the long run: 3.0 MB
    assert peaks[1] < peaks[0] + in_memory / 2, peaks
    for duration in (2.0, 14.0):
        samples = simulation.sample_count(_scenario(duration))
        n = _read_everywhere(tmp_path / f"d{duration:g}" / "run.mcap")
        assert n > 6 * samples                # six topics a sample, markers on top


def test_streamed_mcap_has_the_messages_of_the_whole_log(tmp_path, monkeypatch):
    """run.mcap written chunk by chunk (chunks of 70 rows: markers every 33rd sample and the
    applied torque cross chunk borders) holds the messages of one write of the whole log."""
    from flexarm_tools.recording.offline_bag import write_offline_mcap
    from flexarm_tools.sim import streaming
    monkeypatch.setattr(simulation, "CHUNK_ROWS", 70)
    scen = _scenario(0.5)
    run = streaming.StreamedRun(tmp_path, scen, 1, keep_all=True)
    res = simulate(scen, sink=run)
    run.finish(res.error)
    write_offline_mcap(tmp_path / "ref.mcap", scen, simulate(scen).log,
                       simulation.period_ns(1000))
    streamed, ref = _messages(tmp_path / "run.mcap"), _messages(tmp_path / "ref.mcap")
    assert len(ref) > 6 * 501 and streamed == ref


def test_streamed_mcap_bytes_do_not_depend_on_the_machine_speed(tmp_path, monkeypatch):
    """The same run gives the same run.mcap, byte for byte, on a machine that stalls: here
    its monotonic clock jumps 2 s at every message (the live recorder finishes a chunk
    after 1 s of wall time; written so, the chunk borders of an offline file moved with load)."""
    from flexarm_tools.recording import mcap_io
    from flexarm_tools.sim import streaming
    monkeypatch.setattr(simulation, "CHUNK_ROWS", 70)
    scen = _scenario(0.5)

    def write(out):
        out.mkdir()
        run = streaming.StreamedRun(out, scen, 1, keep_all=True)
        run.finish(simulate(scen, sink=run).error)
        return (out / "run.mcap").read_bytes()
    quiet = write(tmp_path / "quiet")
    clock = iter(range(0, 10**15, 2 * 10**9))
    monkeypatch.setattr(mcap_io.time, "monotonic_ns", lambda: next(clock))
    assert write(tmp_path / "stalling") == quiet


def test_a_stop_is_reported_with_the_rows_before_it():
    """A run that diverges stops with the status text; the rows up to the stop are kept."""
    scen = load_scenario("paper-3.2-constant").with_overrides(duration=0.5, rate_hz=2000,
                                                              discretization="direct")
    chunks = []
    res = simulate(scen, sink=lambda rows: chunks.append(rows.copy()))
    ref = simulate(scen)
    assert "not positive definite" in ref.error and res.error == ref.error
    assert "\n" not in res.error
    np.testing.assert_array_equal(np.concatenate(chunks), ref.log)


def test_absurd_runs_are_refused_with_what_they_would_need(monkeypatch):
    with pytest.raises(ParameterError, match="integer-ns clock"):
        simulate(_scenario(9e9))   # 285 years: beyond the int64 ns stamps of 146 years
    monkeypatch.setattr(simulation, "memory_available", lambda: 1 << 30)
    with pytest.raises(ParameterError, match=r"would need 4\.32 GB in memory"):
        simulate(_scenario(20_000_000 / 1000 - 0.001))   # 20e6 rows of 216 bytes


def _table(scen):
    """``scen`` with theta_d a table (the sine of paper-3.2-sine sampled every 20 ms, rates
    from finite differences): the third compiled trajectory kind."""
    from dataclasses import replace
    from flexarm_msgs_cfg.scenario import TrajectorySpec
    t = np.arange(0.0, 1.0, 0.02)
    theta = np.column_stack([-np.pi / 2 + 0.17 * np.sin(t), 0.17 * np.sin(2 * t)])
    return replace(scen, trajectory=TrajectorySpec("table", t=t, theta=theta))


@pytest.mark.parametrize("command", ["effort", "feedback"])
@pytest.mark.parametrize("name,law,discretization,table", [
    ("paper-3.1-constant", "3.1", "direct", False),
    ("paper-3.2-sine", "3.2", "sampled", False),
    ("paper-3.2-sine", "3.2", "direct", True)])
def test_the_compiled_loop_is_the_python_loop_with_no_latency(name, law, discretization, table,
                                                              command):
    """`simulation._loop` is the compiled form of the one loop: the Python loop
    (`run_command_path`: `SimulatedDriver`'s sample, `DriverTick.tick`, `Plant.step` under
    `run_ticks`) with no delay, one rate and the true state gives the same log to the bit, over
    300 samples of each law, discretization (direct at 10 kHz, where it is stable, SPEC 7) and
    compiled trajectory kind; a feedback command
    evaluated by the driver at its own x0 and t0 is its tau0, so it gives that log too."""
    from flexarm_tools.sim.command_path import CommandPath, run_command_path
    rate = 10000.0 if discretization == "direct" else 1000.0
    scen = load_scenario(name).with_overrides(law=law, discretization=discretization,
                                              rate_hz=rate, duration=299 / rate)
    scen = _table(scen) if table else scen
    log_every = 1 if command == "effort" else 7          # every row; the thinned rows too
    ref = simulate(scen, log_every=log_every)
    got = run_command_path(scen, CommandPath(command=command), log_every=log_every)
    assert ref.error == got.error == "" and len(ref.log) == (299 // log_every) + 1
    assert got.log.tobytes() == ref.log.tobytes()
    assert got.controller_samples == got.driver["accepted_" + command] == 300


def test_the_compiled_loop_stops_where_the_python_loop_stops():
    """A run that leaves the model's valid region: both loops keep the same rows up to the
    plant's stop and both name it (the runaway bound of the command path set aside)."""
    from flexarm_tools.sim.command_path import CommandPath, run_command_path
    scen = load_scenario("paper-3.2-constant").with_overrides(duration=0.5, rate_hz=2000,
                                                              discretization="direct")
    ref = simulate(scen)
    got = run_command_path(scen, CommandPath(runaway_theta_error=math.inf,
                                             runaway_speed=math.inf))
    assert "not positive definite" in ref.error and "not positive definite" in got.error
    assert got.error.startswith("plant stopped at t = ") and got.ran_away
    assert 0 < len(got.log) < 1001 and got.log.tobytes() == ref.log.tobytes()
