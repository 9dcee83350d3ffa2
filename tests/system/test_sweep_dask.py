"""scripts/sweep on a running Dask cluster (scheduler and two workers started here, on loopback):
a worker killed mid-way loses no result, the scheduler re-runs its task on the other one."""
from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DASK = Path(sys.executable).with_name("dask")
pytestmark = pytest.mark.skipif(not DASK.exists(), reason="dask CLI not installed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, timeout: float = 60.0) -> None:
    """Until the scheduler accepts connections (the sweep refuses an address where nothing
    listens, at once: it must not race the scheduler's start-up on a loaded machine)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            assert time.monotonic() < deadline, f"no scheduler listening on port {port}"
            time.sleep(0.1)


def _ids(path: Path) -> list[int]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return [int(r["id"]) for r in csv.DictReader(fh)]


def test_sweep_through_scheduler_survives_a_killed_worker(tmp_path):
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    logs = open(tmp_path / "cluster.log", "w")
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], stdout=logs, stderr=logs, env=env)]
    try:
        _wait_listening(port)
        for _ in range(2):      # no nanny: a killed worker stays dead
            procs.append(subprocess.Popen(
                [str(DASK), "worker", addr, "--host", "127.0.0.1", "--nthreads", "1",
                 "--no-nanny", "--no-dashboard"], stdout=logs, stderr=logs, env=env))
        out = tmp_path / "sweep"
        n = 10
        sweep = subprocess.Popen(
            [sys.executable, "-m", "flexarm_tools.sim.sweep", "--scheduler", addr,
             "--scenario", "paper-3.2-constant", "--param", f"eps=1e-6:1e-4:{n}:log",
             "--duration", "20", "--rate", "1000", "--discretization", "sampled",
             "--curves", "0", "--no-progress", "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        procs.append(sweep)
        deadline = time.monotonic() + 240
        while len(_ids(out / "sweep.csv")) < 2 and sweep.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sweep.poll() is None, "the sweep ended before a worker could be killed"
        victim = procs[1]
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
        text, _ = sweep.communicate(timeout=300)
        assert sweep.returncode == 0, text
        ids = _ids(out / "sweep.csv")
        assert sorted(ids) == list(range(n)), text
        with open(out / "sweep.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        assert all(r["error"] == "" and r["diverged"] == "False" for r in rows), rows
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(10)
        logs.close()


def test_a_scheduler_without_workers_is_a_one_line_error(tmp_path):
    """--scheduler on a cluster no worker has joined: the tasks would wait for ever; the sweep
    waits --worker-timeout for a first worker, then one line naming the address, exit 2."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    with open(tmp_path / "scheduler.log", "w") as log:
        sched = subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port",
                                  str(port), "--no-dashboard"], stdout=log, stderr=log)
    try:
        _wait_listening(port)
        t0 = time.monotonic()
        res = subprocess.run(
            [sys.executable, "-m", "flexarm_tools.sim.sweep", "--scheduler", addr,
             "--worker-timeout", "3", "--param", "eps=1e-6,1e-5", "--duration", "1",
             "--no-progress", "--out", str(tmp_path / "sweep")],
            capture_output=True, text=True, timeout=120)
        took = time.monotonic() - t0
    finally:
        sched.kill()
        sched.wait(10)
    assert res.returncode == 2, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith(f"sweep: --scheduler {addr}: no worker joined within 3 s"), res.stderr
    assert "Traceback" not in res.stderr
    assert took < 60, took           # the 3 s wait and the start-up, not Dask's default waits
