"""scripts/sweep on a running Dask cluster (scheduler and two workers started here, on loopback):
a worker killed mid-way loses no result, the scheduler re-runs its task on the other one.

The `dask` command comes with the project's venv (dask and distributed are pinned in
requirements.txt): a missing one is a broken setup, a failure, not a reason to skip."""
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


@pytest.fixture(autouse=True)
def _dask_cli():
    pinned = any(line.split("==")[0].strip() == "distributed"
                 for line in (REPO / "requirements.txt").read_text().splitlines())
    if not DASK.exists():
        if pinned:
            pytest.fail(f"{DASK} missing although requirements.txt pins distributed: run "
                        "scripts/setup (the venv is incomplete)")
        pytest.skip("dask CLI not installed (and not pinned)")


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
    """Both workers registered before the sweep starts; the one killed has a task in flight and
    results are still missing at the kill (else the test proves nothing); every result arrives
    exactly once, none with an error."""
    from dask.distributed import Client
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
        # both workers in before the sweep: else it may run on one and the kill hit an idle
        # process (or none at all)
        watcher = Client(addr, timeout="60s")
        procs.insert(0, watcher)
        watcher.wait_for_workers(2, timeout=120)
        pid_of = watcher.run(os.getpid)             # worker address -> its process
        out = tmp_path / "sweep"
        # 120 s runs: about 2 s of CPU each, so that most tasks are still to run when the first
        # two are in (20 s runs took 0.3 s: the sweep was over before a kill could land)
        n = 10
        sweep = subprocess.Popen(
            [sys.executable, "-m", "flexarm_tools.sim.sweep", "--scheduler", addr,
             "--scenario", "paper-3.2-constant", "--param", f"eps=1e-6:1e-4:{n}:log",
             "--duration", "120", "--rate", "1000", "--discretization", "sampled",
             "--curves", "0", "--no-progress", "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        procs.append(sweep)
        deadline = time.monotonic() + 240
        while len(_ids(out / "sweep.csv")) < 2 and sweep.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sweep.poll() is None, "the sweep ended before a worker could be killed"
        # a result the sweep has written is released: no worker keeps it (else the kill would
        # make the scheduler run that task again, a whole run for nothing)
        deadline = time.monotonic() + 5            # milliseconds when released

        def held() -> list:
            # keys flexarm-sweep-ID-PID-TOKEN (TOKEN: the sweep's call, hex)
            written = {f"flexarm-sweep-{i}-{sweep.pid}" for i in _ids(out / "sweep.csv")}
            return [k for keys in watcher.has_what().values() for k in keys
                    if str(k).rsplit("-", 1)[0] in written]
        while held() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert sweep.poll() is None and not held(), held()
        # the victim: a worker with a task of this sweep in flight
        busy = [a for a, keys in watcher.processing().items()
                if any("flexarm-sweep-" in str(k) for k in keys)]
        assert busy, "no worker had a task in flight"
        victim = next(p for p in procs[2:4] if p.pid == pid_of[busy[0]])
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
        at_kill = len(_ids(out / "sweep.csv"))     # read after the kill: an upper bound
        assert 0 < at_kill < n, f"{at_kill} of {n} results in at the kill: not mid-sweep"
        text, _ = sweep.communicate(timeout=300)
        assert sweep.returncode == 0, text
        ids = _ids(out / "sweep.csv")
        assert sorted(ids) == list(range(n)), text
        with open(out / "sweep.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        assert all(r["error"] == "" and r["diverged"] == "False" for r in rows), rows
    finally:
        for p in procs:
            if isinstance(p, Client):
                p.close()
                continue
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
