"""Shared pytest fixtures of flexarm.

* DDS never leaves loopback: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST is forced for the test
  process and every subprocess started with ``ros_env``.
* ROS domains never collide: every worker of a run (pytest-xdist) owns its own block of domain
  ids in 1..80; the first id of the block is the worker's default (``os.environ`` at import,
  for in-process rclpy in tests that do not ask for a domain), the others are handed out one per
  test by ``ros_domain_id`` / ``ros_env``. The blocks are shifted by an offset drawn from the run's
  id, so two runs at the same time rarely share a domain. Set FLEXARM_DOMAIN_BASE (0..79) to
  choose the offset. (81..101 are the tools' private domains, 0 the users' default.)
* ``ros_env`` is a copy of ``os.environ`` with the venv and the colcon install space
  (ros_ws/install) set up, so subprocesses can run ``ros_ws/install/<pkg>/lib/<pkg>/<exe>`` (or
  ``scripts/ros2run``) directly. It also sets ROS_DOMAIN_ID of the test process to the same
  domain for the test's duration, so an in-process rclpy node (``rclpy.init()`` inside the test)
  talks to the test's subprocesses.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
# flexarm_msgs: the interface package (generated Python module and libraries)
PACKAGES = ("flexarm_msgs", "flexarm_msgs_cfg", "flexarm_plant", "flexarm_controller",
            "flexarm_tools")
INSTALL = REPO_ROOT / "ros_ws" / "install"
VENV = REPO_ROOT / ".venv"
PYVER = f"python{sys.version_info.major}.{sys.version_info.minor}"

# 1..80: the test suite; 81..101 are the private domains of scripts/run, bench and soak
# (flexarm_tools.ops.launcher.PRIVATE_DOMAINS), 0 is the default domain users run nodes in.
DOMAIN_MIN, DOMAIN_MAX = 1, 80
_N_DOMAINS = DOMAIN_MAX - DOMAIN_MIN + 1

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# the test process's own participants (probes) get the nodes' DDS settings, their transport
# included (no shared-memory port; docs/nodes.md "Transport"), before the first one exists:
# Fast DDS reads its profile once per process
from flexarm_msgs_cfg.dds_env import dds_environment  # noqa: E402

dds_environment(os.environ)

# The rate (Hz) of the real-time tests' loop (plant, controller, recorder and the test's probe on
# one machine). 250 Hz: what a shared 2-core machine serves the Python nodes with few late
# commands (2026-12-16, scripts/run paper-3.1-sine 15 s: 3 % of the ticks without a fresh
# command at 250 Hz, 19 % at 500 Hz, 99 % at 1 kHz); the sampled law at 250 Hz tracks with one
# or two periods of delay (offline --delay-periods 1 and 2: theta2 RMS 3.6e-3 / 5.9e-3 rad, the
# pre-flight check stable). What 1 kHz needs is measured, not asserted: scripts/soak --rate 1000,
# scripts/bench --only soak. FLEXARM_TEST_RT_RATE=1000 runs the real-time tests at 1 kHz.
def _rt_rate() -> float:
    raw = os.environ.get("FLEXARM_TEST_RT_RATE", "250")
    try:
        rate = float(raw)
    except ValueError:
        rate = float("nan")
    if not (10.0 <= rate <= 10000.0) or 1e9 % rate:
        raise pytest.UsageError(f"FLEXARM_TEST_RT_RATE={raw!r}: a rate in 10..10000 Hz whose "
                                f"period is a whole number of nanoseconds")
    return rate


RT_RATE = _rt_rate()
RT_PERIOD_NS = int(1e9 // RT_RATE)


def rt_samples(seconds: float) -> int:
    """How many samples of the real-time tests' loop ``seconds`` hold (counts in the real-time
    tests are written as times, so they mean the same at any RT_RATE)."""
    return int(round(seconds * RT_RATE))

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("NUMBA_CACHE_DIR", str(VENV / "numba_cache"))


def _worker_index_and_count() -> tuple[int, int]:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")  # "gw3" under xdist, unset otherwise
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") or 1)
    index = int(worker[2:]) if worker.startswith("gw") and worker[2:].isdigit() else 0
    return index, max(count, 1)


def _run_offset() -> int:
    if os.environ.get("FLEXARM_DOMAIN_BASE", "").strip():
        return int(os.environ["FLEXARM_DOMAIN_BASE"]) % _N_DOMAINS
    # Same for all workers of one xdist run; without xdist, the pytest process id.
    run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
    return int(hashlib.sha256(run_id.encode()).hexdigest(), 16) % _N_DOMAINS


_WORKER, _WORKERS = _worker_index_and_count()
_BLOCK = max(_N_DOMAINS // _WORKERS, 1)
_OFFSET = _run_offset()


def _domain(slot: int) -> int:
    """Domain id of slot `slot` (0.._BLOCK-1) of this worker's block, in DOMAIN_MIN..DOMAIN_MAX."""
    return DOMAIN_MIN + (_OFFSET + _WORKER * _BLOCK + slot % _BLOCK) % _N_DOMAINS


# Slot 0: the worker's default domain; slots 1.._BLOCK-1 cycle through the tests of this worker.
WORKER_DEFAULT_DOMAIN = _domain(0)
os.environ["ROS_DOMAIN_ID"] = str(WORKER_DEFAULT_DOMAIN)
_test_slots = itertools.cycle(range(1, _BLOCK)) if _BLOCK > 1 else itertools.repeat(0)


def _prepend(env: dict, var: str, *entries: str) -> None:
    old = [p for p in env.get(var, "").split(os.pathsep) if p]
    env[var] = os.pathsep.join(list(entries) + [p for p in old if p not in entries])


def install_space_env(base: dict | None = None, domain_id: int | None = None) -> dict:
    """A copy of `base` (default os.environ) with the venv + colcon install space (what
    scripts/env.sh sets), loopback-only DDS and, if given, ROS_DOMAIN_ID=domain_id."""
    env = dict(os.environ if base is None else base)
    prefixes = [str(INSTALL / p) for p in reversed(PACKAGES)]  # last built first, like colcon
    env["VIRTUAL_ENV"] = str(VENV)
    _prepend(env, "PATH", str(VENV / "bin"))
    _prepend(env, "AMENT_PREFIX_PATH", *prefixes, str(VENV))
    _prepend(env, "CMAKE_PREFIX_PATH", *prefixes, str(VENV))
    _prepend(env, "PYTHONPATH", *[f"{p}/lib/{PYVER}/site-packages" for p in prefixes])
    _prepend(env, "LD_LIBRARY_PATH", str(INSTALL / "flexarm_msgs" / "lib"))  # its type support
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("MPLBACKEND", "Agg")
    env.setdefault("NUMBA_CACHE_DIR", str(VENV / "numba_cache"))
    env["PYTHONUNBUFFERED"] = "1"  # subprocess output arrives while the test runs
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    return env


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (Path)."""
    return REPO_ROOT


def _lock_domain(first_slot: int):
    """(domain, lock file) of the first slot from ``first_slot`` on whose domain no other
    pytest session on this machine holds (an flock in /tmp, held for the test): two sessions
    (two checkouts, a second terminal) never share a domain, whose nodes would hear each other."""
    from flexarm_tools.ops.launcher import try_lock
    n = max(_BLOCK - 1, 1)                    # slots 1.._BLOCK-1 (slot 0: the worker default)
    for i in range(n):
        domain = _domain(1 + (first_slot - 1 + i) % n if _BLOCK > 1 else 0)
        fh = try_lock(f"/tmp/flexarm-test-domain-{domain}.lock")
        if fh is not None:
            return domain, fh
    return _domain(first_slot), None          # all taken: share, as before the locks


@pytest.fixture
def ros_domain_id(monkeypatch):
    """A ROS_DOMAIN_ID (1..80) no other test running at the same time uses (in this session: its
    own slot; in another session: the slot's lock); also set in os.environ for the duration of
    the test (for in-process rclpy.init())."""
    domain, lock = _lock_domain(next(_test_slots))
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    yield domain
    if lock is not None:
        lock.close()


@pytest.fixture
def ros_env(ros_domain_id) -> dict:
    """Environment dict for subprocesses of this test: os.environ + venv + colcon install space,
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and this test's own ROS_DOMAIN_ID."""
    return install_space_env(domain_id=ros_domain_id)


TIERS = ("unit", "ros", "system")


def pytest_collection_modifyitems(config, items):
    """Each test carries the marker of its tier, the directory it lives in (tests/<tier>/)."""
    for item in items:
        parts = Path(str(item.fspath)).resolve().relative_to(REPO_ROOT / "tests").parts
        if parts and parts[0] in TIERS:
            item.add_marker(getattr(pytest.mark, parts[0]))
