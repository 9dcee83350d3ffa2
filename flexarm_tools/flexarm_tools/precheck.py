"""First use: a command's arguments and input files checked before the minutes of setup.

On a fresh clone scripts/setup spends minutes on pip and colcon; a misspelled key in a scenario
file must not wait for them (nor be hidden behind a harness's timeout). So the scripts, while the
setup is unfinished, first create only the venv with the few pinned wheels the checks import
(``scripts/setup --check-env``), then run the command's own ``main`` in check mode:

    python -m flexarm_tools.precheck flexarm_tools.sim.cli_simulate --scenario s.yaml ...

``main`` parses and validates exactly as in a real run (the same code, so the same line and exit
code 2) and calls `checkpoint` where the validation ends and the work would begin; in check mode
that stops it. Exit codes of this module: 0 = the checks passed, or could not be made here
(an import the light venv lacks, any other failure): set up and run the command for real, which
decides; 2 = bad input, the one line is printed, stop; 3 = the command finished without
reaching its checkpoint (``--help``): its output is printed, nothing to set up for it.

The light venv has numpy and PyYAML (what the strict loaders of flexarm_msgs_cfg import), not
numba: its compiler (llvmlite) is most of the download. Every compiled function of flexarm comes
through `flexarm_msgs_cfg.jit`, so without numba that one module is replaced by a stand-in whose
functions, if called, end the check as "not judged" (a validation never runs compiled code; if
one did, the real run would judge it). Likewise a module the light venv lacks (mcap for replay's
reader) leaves that check to the real run.

What the check prints is held back and shown only when it stops the command (2 or 3), so a
passing check adds nothing to the real run's output.
"""
from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import sys
from typing import NamedTuple

PASSED, BAD_INPUT, FINISHED = 0, 2, 3


class NotJudged(Exception):
    """Compiled code was called in check mode without numba: the check cannot judge."""


def _jit_stand_in():
    """`flexarm_msgs_cfg.jit` without numba: decorates as usual, refuses to run."""
    import types

    def njit(func):
        def compiled(*args, **kwargs):
            raise NotJudged(f"{func.__qualname__} needs numba")
        compiled.__name__, compiled.__qualname__ = func.__name__, func.__qualname__
        compiled.py_func = func
        return compiled

    def bind(func, *args):
        return func

    m = types.ModuleType("flexarm_msgs_cfg.jit", "stand-in of flexarm_msgs_cfg.jit for the "
                         "first-use check (flexarm_tools.precheck): numba is not installed yet")
    # every decorator of the real module (tests/unit/test_precheck.py compares the two): one
    # missing makes every compiled module's import fail, and the check judge nothing
    def njit_fast(func=None, **options):        # @njit_fast and @njit_fast(refcount=False)
        return njit if func is None else njit(func)

    m.njit, m.njit_fast, m.bind = njit, njit_fast, bind
    return m


class ChecksPassed(BaseException):
    """Raised by `checkpoint` in check mode (a BaseException: a command's ``except Exception``
    must not swallow it)."""


_active = False


def checkpoint() -> None:
    """Where a command's validation of its arguments and files ends: in check mode it stops the
    command here; in a real run it does nothing."""
    if _active:
        raise ChecksPassed


class Verdict(NamedTuple):
    """How a check ended: ``outcome`` is "checkpoint" (validation passed), "exit" (``main``
    returned or exited with ``code`` before its checkpoint) or "error" (it raised ``error``:
    not judged here); ``out``/``err``: what it printed."""
    outcome: str
    code: object = None
    out: str = ""
    err: str = ""
    error: str = ""


def verdict(module: str, argv: list[str]) -> Verdict:
    """Run ``module.main(argv)`` in check mode (nothing printed; see `Verdict`)."""
    global _active
    out, err = io.StringIO(), io.StringIO()
    if "flexarm_msgs_cfg.jit" not in sys.modules and importlib.util.find_spec("numba") is None:
        sys.modules["flexarm_msgs_cfg.jit"] = _jit_stand_in()
    _active = True
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = importlib.import_module(module).main(argv)
            except SystemExit as exc:          # argparse: 2 on a bad option, 0 after --help
                code = exc.code
    except ChecksPassed:
        return Verdict("checkpoint", None, out.getvalue(), err.getvalue())
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 - e.g. a module the light venv lacks
        return Verdict("error", None, out.getvalue(), err.getvalue(), f"{type(exc).__name__}: {exc}")
    finally:
        _active = False
    return Verdict("exit", code, out.getvalue(), err.getvalue())


def check(module: str, argv: list[str]) -> int:
    """The exit code of the first-use check (module doc); prints what the command printed when
    it stops the command."""
    v = verdict(module, argv)
    if v.outcome == "exit" and v.code in (None, 0, BAD_INPUT):
        sys.stdout.write(v.out)
        sys.stderr.write(v.err)
        return BAD_INPUT if v.code == BAD_INPUT else FINISHED
    # passed; or not judged here (an import the light venv lacks, an exit code that is not the
    # bad-input one): the real run, set up, decides and says it in its own words
    return PASSED


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print("usage: python -m flexarm_tools.precheck MODULE [ARGS...]", file=sys.stderr)
        return 2
    # run as __main__, this file is a second module object: the commands call the checkpoint of
    # the imported flexarm_tools.precheck, so its `check` is the one that must run
    me = importlib.import_module("flexarm_tools.precheck")
    try:
        return me.check(argv[0], argv[1:])
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
