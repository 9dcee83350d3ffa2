"""node_support.realtime_scheduling: SCHED_FIFO for the process's threads, but never for Fast
DDS's asynchronous writer thread, which polls a writer's mutex (try_lock and round again) and at
SCHED_FIFO starves the thread that holds it (NORMAL_THREADS)."""
from __future__ import annotations

import ctypes
import os
import threading

import pytest

from flexarm_msgs_cfg import node_support

PR_SET_NAME = 15


def _named_thread(name: str, ready: threading.Event, done: threading.Event, tids: dict):
    ctypes.CDLL(None).prctl(PR_SET_NAME, name.encode(), 0, 0, 0)
    tids[name] = threading.get_native_id()
    ready.set()
    done.wait(60)


def test_the_async_writer_thread_stays_normal_the_others_get_fifo():
    done, tids, threads = threading.Event(), {}, []
    for name in ("dds.asyn.0.0", "dds.shm.7411", "dds.ev.0"):
        ready = threading.Event()
        t = threading.Thread(target=_named_thread, args=(name, ready, done, tids), daemon=True)
        t.start()
        ready.wait(10)
        threads.append(t)
    before = {tid: os.sched_getscheduler(tid) for tid in map(int, os.listdir("/proc/self/task"))}
    try:
        why = node_support.realtime_scheduling(1)
        if why:
            pytest.skip(why)                     # not permitted here: nothing changed
        assert node_support.thread_name(tids["dds.asyn.0.0"]) == "dds.asyn.0.0"
        assert os.sched_getscheduler(tids["dds.asyn.0.0"]) == os.SCHED_OTHER
        assert os.sched_getscheduler(tids["dds.shm.7411"]) == os.SCHED_FIFO
        assert os.sched_getscheduler(tids["dds.ev.0"]) == os.SCHED_FIFO
        assert os.sched_getscheduler(threading.get_native_id()) == os.SCHED_FIFO
    finally:
        # the test process back to what it was: a SCHED_FIFO pytest would starve the machine
        for tid, policy in before.items():
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(0))
            except OSError:
                pass
        done.set()
        for t in threads:
            t.join(10)
    assert node_support.realtime_scheduling(0).startswith("sched_priority 0")


def test_thread_name_of_a_thread_that_is_gone_is_empty():
    assert node_support.thread_name(2 ** 22 + 12345) == ""


def test_nodes_publish_synchronously_unless_the_user_chose():
    """The async writer thread stays at normal scheduling (above), so the nodes must not hand
    their samples to it: rmw_fastrtps's publication mode defaults to SYNCHRONOUS in run_main."""
    from flexarm_msgs_cfg.node_support import PUBLICATION_MODE_ENV, dds_environment
    env = {}
    dds_environment(env)                 # also selects the nodes' profile (test_dds_profile.py)
    assert env[PUBLICATION_MODE_ENV] == "SYNCHRONOUS"
    env = {PUBLICATION_MODE_ENV: "ASYNCHRONOUS"}
    dds_environment(env)
    assert env[PUBLICATION_MODE_ENV] == "ASYNCHRONOUS"
