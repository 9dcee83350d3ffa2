"""Child processes that die with the process that started them, whatever kills it.

A node started by ``scripts/run`` (or bench, soak, a test) must not outlive it: not after
Ctrl-C (the launcher stops its nodes in order), and not after ``kill -9`` of the launcher
either, which gives it no chance to stop anything. Linux has a mechanism that survives SIGKILL
of the parent: ``prctl(PR_SET_PDEATHSIG, sig)`` makes the kernel send ``sig`` to a process when
the thread that forked it exits. It is kept across ``execve`` (not across ``fork``), so

    popen(cmd, death_signal=signal.SIGTERM, ...)

starts ``python -I -S lifetime.py PARENT_PID SIG -- cmd...``: this file, run as a script, sets
the death signal, checks that the parent is still the one that started it (it may have died
between fork and prctl: then the signal would never come, so it exits instead), and execs
``cmd`` in place (the same PID: ``Popen.pid`` is the node's). No Python code runs between fork
and exec in the parent's process (``preexec_fn`` is unsafe with the DDS threads of an rclpy
context), and ``scripts/ros2run`` keeps the death signal too: it ``exec``s the node.

Caveat (Linux semantics): the signal fires when the *thread* that called ``popen`` exits, so
call it from a thread that lives as long as the child should (the main thread, in our tools).

Which signal: SIGTERM by default; a node stops on it as on Ctrl-C (the recorder finishes its
MCAP file: complete, no ``recover`` needed). ``death_signal=signal.SIGKILL`` where nothing is
left to save and the exit must be immediate.

`descendants` and `alive` are for checks (tests/system/test_lifetime.py).
"""
from __future__ import annotations

import os
import signal
import sys

PR_SET_PDEATHSIG = 1          # <linux/prctl.h>


def tied_command(cmd, death_signal: int = signal.SIGTERM, parent: int | None = None) -> list:
    """argv that runs ``cmd`` with the death signal set (parent: default this process)."""
    parent = os.getpid() if parent is None else parent
    return [sys.executable, "-I", "-S", os.path.abspath(__file__), str(parent),
            str(int(death_signal)), "--", *[str(c) for c in cmd]]


def popen(cmd, death_signal: int = signal.SIGTERM, **kwargs):
    """``subprocess.Popen(cmd, **kwargs)`` whose process gets ``death_signal`` when this one
    (its thread calling popen) exits, however it ends."""
    import subprocess
    return subprocess.Popen(tied_command(cmd, death_signal), **kwargs)


def run(cmd, death_signal: int = signal.SIGTERM, timeout: float | None = None, **kwargs):
    """``subprocess.run`` with the death signal (a test killed by its timeout leaves no node)."""
    import subprocess
    return subprocess.run(tied_command(cmd, death_signal), timeout=timeout, **kwargs)


# ---------------------------------------------------------------------------- checks
def _stat(pid: int):
    """(state, ppid, start time) of /proc/PID/stat, None if there is no such process."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            data = fh.read().decode("ascii", "replace")
    except OSError:
        return None
    rest = data[data.rindex(")") + 2:].split()      # the name may hold spaces and ')'
    return rest[0], int(rest[1]), int(rest[19])


def start_time(pid: int) -> int | None:
    """The process's start time (clock ticks since boot): with the PID, it names one process
    (a PID can be reused)."""
    st = _stat(pid)
    return None if st is None else st[2]


def alive(pid: int, started: int | None = None) -> bool:
    """The process exists and is not a zombie (an exited child nobody reaped yet is dead);
    with ``started``, it is also the same process (not a reused PID)."""
    st = _stat(pid)
    if st is None or st[0] in ("Z", "X"):
        return False
    return started is None or st[2] == started


def descendants(pid: int) -> dict:
    """{pid: start time} of every live descendant of ``pid`` (children, theirs, ...)."""
    children: dict[int, list] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            st = _stat(int(name))
            if st is not None:
                children.setdefault(st[1], []).append((int(name), st[2]))
    out, todo = {}, [pid]
    while todo:
        for child, started in children.get(todo.pop(), ()):
            if child not in out:
                out[child] = started
                todo.append(child)
    return out


def arm(parent: int, sig: int) -> None:
    """In the child: the kernel sends ``sig`` to this process when its parent exits; if the
    parent is not ``parent`` any more (it died before the signal was armed: the signal would
    never come), exit at once (128 + sig). Also what a Dask worker of scripts/sweep runs at its
    start (sim/worker_lifetime.py)."""
    import ctypes
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        sys.stderr.write(f"lifetime: prctl(PR_SET_PDEATHSIG) failed: {os.strerror(err)}\n")
        os._exit(1)
    if os.getppid() != parent:
        # the parent is gone already (it died before the signal was armed): do not start
        os._exit(128 + int(sig))


PARENT_ENV = "FLEXARM_LIFETIME_PARENT"


def tie_spawned_child(module_name: str) -> None:
    """First thing of a main module whose process spawns multiprocessing children (the workers
    of a Dask LocalCluster: scripts/sweep, scripts/bench). multiprocessing's spawn imports the
    parent's main module as ``__mp_main__`` in every child before it unpickles anything (before
    Dask's own watch of its parent, or a worker preload, runs: seconds later on a loaded
    machine), so there the child arms SIGKILL for when its parent exits (even by kill -9), or
    exits at once if the parent, whose PID the parent left in the environment, is gone already.
    In the parent (``__main__``) it only leaves that PID."""
    if module_name == "__main__":
        os.environ[PARENT_ENV] = str(os.getpid())
    elif module_name == "__mp_main__":
        try:
            parent = int(os.environ.get(PARENT_ENV, ""))
        except ValueError:
            parent = os.getppid()
        arm(parent, signal.SIGKILL)
        os.environ[PARENT_ENV] = str(os.getpid())   # for a child of its own


def _exec_tied(argv) -> None:
    """The wrapper: ``PARENT SIG -- cmd...``."""
    parent, sig = int(argv[0]), int(argv[1])
    cmd = argv[3:] if len(argv) > 2 and argv[2] == "--" else argv[2:]
    if not cmd:
        sys.stderr.write("lifetime: no command\n")
        os._exit(2)
    arm(parent, sig)
    try:
        os.execvp(cmd[0], cmd)
    except OSError as exc:
        sys.stderr.write(f"lifetime: cannot run {cmd[0]}: {exc.strerror}\n")
        os._exit(127)


if __name__ == "__main__":
    try:
        _exec_tied(sys.argv[1:])
    except KeyboardInterrupt:      # Ctrl-C before the command started: it never ran
        os._exit(130)
