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

The check needs only PyYAML (the strict loaders of flexarm_msgs_cfg): the venv's, or the base
interpreter's when it has one (``--check-env`` prints which), so that a refusal on first use
downloads nothing. numba and numpy are replaced by stand-ins when absent: their download (with
llvmlite) took up to a minute, and a validation needs neither. Every compiled function comes
through `flexarm_msgs_cfg.jit`, whose stand-in refuses to run; the numpy stand-in gives names
that modules can import, annotate with and even compute module constants from, and ends the
check when a value has to become a Python one (`_Unjudged`). Ending means "not judged": the
real run, set up, decides. So the check judges what the loaders validate before any numpy
result is used (keys, units, ranges of the scenario's own entries; the robot's physics checks
come after them, `Scenario.from_dict`). Likewise a module the light venv lacks (mcap for
replay's reader) leaves that check to the real run.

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


class NotJudged(BaseException):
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


class _Unjudged(type):
    """What the numpy stand-in gives for every name: a class that can be annotated, subscripted,
    subclassed and tested with isinstance (always False). Calls and arithmetic give it back, so
    that modules with numpy constants import; turning it into a Python value (bool, float, int,
    len, iteration, comparison, text) ends the check as "not judged" (`NotJudged`)."""

    def __getattr__(cls, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _unjudged(f"{cls.__qualname__}.{name}")

    def _same(cls, *args, **kwargs):
        return cls

    def _refuse(cls, *args, **kwargs):
        raise NotJudged(f"{cls.__qualname__} needs numpy")

    __call__ = __getitem__ = __setitem__ = __eq__ = __ne__ = __neg__ = __pos__ = __abs__ = _same
    __add__ = __radd__ = __sub__ = __rsub__ = __mul__ = __rmul__ = __truediv__ = _same
    __rtruediv__ = __floordiv__ = __pow__ = __rpow__ = __matmul__ = __rmatmul__ = _same
    __and__ = __or__ = __invert__ = _same
    __hash__ = type.__hash__
    __float__ = __int__ = __index__ = __bool__ = __len__ = __iter__ = __contains__ = _refuse
    __lt__ = __le__ = __gt__ = __ge__ = __format__ = __str__ = _refuse


_UNJUDGED: dict[str, type] = {}


def _unjudged(qualname: str) -> type:
    """The one stand-in of ``qualname`` (``np.float64 is np.float64``, as with numpy)."""
    if qualname not in _UNJUDGED:
        _UNJUDGED[qualname] = _Unjudged(qualname.rpartition(".")[2], (), {"__qualname__": qualname})
    return _UNJUDGED[qualname]


class _NumpyStandIn:
    """Import hook: ``numpy`` and its submodules as stand-ins (the light venv has no numpy).
    Names resolve at import, so modules that only annotate with numpy types or use it later
    import; a validation that reaches numpy ends the check as "not judged"."""

    def find_spec(self, name, path=None, target=None):
        if name == "numpy" or name.startswith("numpy."):
            return importlib.util.spec_from_loader(name, self, is_package=True)
        return None

    def create_module(self, spec):
        import types

        m = types.ModuleType(spec.name, "stand-in of numpy for the first-use check")
        m.__path__ = []
        m.__getattr__ = lambda attr: _unjudged(f"{spec.name}.{attr}")   # PEP 562
        return m

    def exec_module(self, module):
        pass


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
    if importlib.util.find_spec("numpy") is None and not any(
            isinstance(f, _NumpyStandIn) for f in sys.meta_path):
        if "numpy" in sys.modules:          # None there: the import blocked; the stand-in's turn
            del sys.modules["numpy"]
        sys.meta_path.insert(0, _NumpyStandIn())     # before the path finders (a hidden numpy)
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
