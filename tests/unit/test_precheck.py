"""flexarm_tools.precheck: a command's own main, stopped where its validation ends (first use,
before the setup; scripts/first_use.sh). In process: no setup, no subprocess. The end-to-end
case on a fresh copy of the repository is tests/system/test_first_use.py."""
from __future__ import annotations

import pytest

from flexarm_tools import precheck
from flexarm_tools.precheck import BAD_INPUT, FINISHED, PASSED

SIMULATE = "flexarm_tools.sim.cli_simulate"


def test_valid_input_passes_and_nothing_runs(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["--scenario", "paper-3.1-constant", "--duration", "0.01", "--out", str(out),
            "--no-mcap"]
    assert precheck.verdict(SIMULATE, argv).outcome == "checkpoint"
    assert precheck.check(SIMULATE, argv) == PASSED
    assert not (out / "run.csv").exists()          # stopped before the simulation
    assert capsys.readouterr().err == ""          # the real run prints its own lines


def test_bad_scenario_file_is_its_one_line(tmp_path, capsys):
    scen = tmp_path / "s.yaml"
    scen.write_text("scenario:\n  name: x\n  controler: {law: '3.1'}\n")
    code = precheck.check(SIMULATE, ["--scenario", str(scen), "--out", str(tmp_path / "o")])
    assert code == BAD_INPUT
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1, lines
    assert "s.yaml:3" in lines[0] and "scenario.controler" in lines[0]
    assert "did you mean `controller`?" in lines[0]


def test_bad_option_of_the_launcher(tmp_path, capsys):
    code = precheck.check("flexarm_tools.ops.launcher",
                          ["--scenario", "paper-3.2-sine", "--timeout", "-1",
                           "--out", str(tmp_path / "r")])
    assert code == BAD_INPUT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--timeout" in err and "-1" in err


def test_help_is_answered_and_finishes(capsys):
    assert precheck.check(SIMULATE, ["--help"]) == FINISHED
    assert "usage: scripts/simulate" in capsys.readouterr().out


def test_what_cannot_be_judged_goes_on_to_the_real_run(capsys):
    # a module the check cannot import (on first use: one the light venv lacks) is no verdict
    assert precheck.verdict("flexarm_tools.no_such_module", []).outcome == "error"
    assert precheck.check("flexarm_tools.no_such_module", []) == PASSED
    assert capsys.readouterr() == ("", "")


def test_the_jit_stand_in_refuses_to_run_compiled_code(tmp_path):
    """Without numba (first use) compiled functions exist but end the check as not judged."""
    jit = precheck._jit_stand_in()

    @jit.njit
    def kernel(x):
        return x + 1

    assert kernel.py_func(1) == 2
    with pytest.raises(precheck.NotJudged, match="kernel needs numba"):
        kernel(1)
    assert jit.bind(kernel, 1.0) is kernel
    for decorate in (jit.njit_fast, jit.njit_fast(refcount=False, inline="always")):
        fast = decorate(kernel.py_func)
        assert fast.py_func(2) == 3
        with pytest.raises(precheck.NotJudged, match="kernel needs numba"):
            fast(1)


def test_the_jit_stand_in_has_every_name_of_the_real_module():
    """A decorator missing from the stand-in (njit_fast once was) makes every compiled module's
    import fail in check mode: first use then ran the whole setup before refusing bad input."""
    import inspect
    from flexarm_msgs_cfg import jit as real
    public = {n for n, f in vars(real).items()
              if inspect.isfunction(f) and f.__module__ == real.__name__ and not n.startswith("_")}
    assert public and public <= set(vars(precheck._jit_stand_in()))


@pytest.mark.parametrize("module", ["flexarm_tools.sim.cli_simulate", "flexarm_tools.sim.sweep",
                                    "flexarm_tools.ops.launcher"])
def test_the_commands_import_with_the_stand_in(module):
    """Each command's module imports in check mode without numba: its checks can run."""
    import importlib
    import sys
    saved = dict(sys.modules)
    try:
        for name in [n for n in sys.modules if n.startswith(("flexarm_", "numba"))]:
            del sys.modules[name]
        sys.modules["flexarm_msgs_cfg.jit"] = precheck._jit_stand_in()
        sys.modules["numba"] = None                          # import numba: ImportError
        importlib.import_module(module)
    finally:                    # the modules imported with the stand-in go, the real ones back
        for name in set(sys.modules) - set(saved):
            del sys.modules[name]
        sys.modules.update(saved)


def test_the_numpy_stand_in_imports_and_refuses_values():
    """Names, annotations and module constants work; a value needed as a Python one ends the
    check as not judged (never a wrong verdict from a made-up number)."""
    np = precheck._NumpyStandIn().create_module(
        __import__("importlib.util").util.spec_from_loader("numpy", None))
    X_TYP = np.array([1.0, 2.0]) * 2 + np.pi
    assert not isinstance(1.0, np.ndarray) and np.float64 is np.float64
    assert np.typing.NDArray[np.float64] is np.typing.NDArray
    for use in (bool, float, int, len, iter, str, lambda v: v < 1, lambda v: f"{v:g}"):
        with pytest.raises(precheck.NotJudged, match="needs numpy"):
            use(X_TYP)


def _without_numpy(fn):
    """``fn()`` as on a first use with no numpy and no numba installed (in process: the real
    modules are hidden while it runs and back afterwards)."""
    import sys
    saved, finders = dict(sys.modules), list(sys.meta_path)
    try:
        for name in [n for n in sys.modules if n.startswith(("flexarm_", "numba", "numpy"))]:
            del sys.modules[name]
        sys.modules["numpy"] = sys.modules["numba"] = None       # import numpy: ImportError
        return fn()
    finally:
        sys.meta_path[:] = finders
        for name in set(sys.modules) - set(saved):
            del sys.modules[name]
        sys.modules.update(saved)


@pytest.mark.parametrize("entry, bad, words", [
    ("  controller: {law: \"3.2\"}", "  controler: {law: \"3.2\"}",
     ["s.yaml:", "scenario.controler", "did you mean `controller`?"]),
    ("    theta: {value: [-90.0, 0.0], unit: deg}", "    theta: [-90.0, 0.0]",
     ["s.yaml:15", "scenario.initial_state.theta", "angle without a unit"]),
    ("    offset: {value: [-90.0, 0.0], unit: deg}", "    offset: [-90.0, 0.0]",
     ["s.yaml:11", "scenario.trajectory.offset", "angle without a unit"]),
])
def test_without_numpy_a_bad_scenario_is_still_refused(tmp_path, entry, bad, words):
    """First use downloads no numpy (it took up to a minute): the scenario's own keys and units
    are judged with the stand-in, the same line as the real run's."""
    from flexarm_msgs_cfg.params import SCENARIO_DIR
    text = (SCENARIO_DIR / "paper-3.2-sine.yaml").read_text()
    assert entry in text
    scen = tmp_path / "s.yaml"
    scen.write_text(text.replace(entry, bad))
    argv = ["--scenario", str(scen), "--out", str(tmp_path / "o")]
    real = precheck.verdict(SIMULATE, argv)
    light = _without_numpy(lambda: (precheck.verdict(SIMULATE, argv),
                                    getattr(__import__("sys").modules.get("numpy"), "__doc__", "")))
    assert light[1].startswith("stand-in")                  # the check ran without numpy
    assert light[0].outcome == real.outcome == "exit" and light[0].code == real.code == BAD_INPUT
    assert light[0].err == real.err
    for word in words:
        assert word in light[0].err, (word, light[0].err)


def test_without_numpy_a_valid_scenario_is_left_to_the_real_run(tmp_path):
    """The robot's physics checks need numpy: not judged, so the setup and the run decide."""
    argv = ["--scenario", "paper-3.2-sine", "--out", str(tmp_path / "o")]
    v = _without_numpy(lambda: precheck.verdict(SIMULATE, argv))
    assert v.outcome == "error" and "needs numpy" in v.error
    assert _without_numpy(lambda: precheck.check(SIMULATE, argv)) == PASSED


def test_checkpoint_is_a_no_op_outside_check_mode():
    precheck.checkpoint()                     # a real run goes on


@pytest.mark.parametrize("module, argv", [
    ("flexarm_tools.sim.sweep", ["--scenario", "paper-3.2-constant", "--param", "eps=1e-6",
                                 "--duration", "0.1", "--no-progress", "--out", "{tmp}/s"]),
    ("flexarm_tools.ops.launcher", ["--scenario", "paper-3.2-sine", "--out", "{tmp}/r"]),
    ("flexarm_tools.ops.bench", ["--only", "offline", "--quick", "--json", "{tmp}/b.json"]),
    ("flexarm_tools.ops.soak", ["--duration", "5", "--out", "{tmp}/soak"]),
    ("flexarm_tools.ops.check_driver", ["--duration", "1"]),
])
def test_each_command_stops_at_its_checkpoint(module, argv, tmp_path, capsys):
    """Valid input: PASSED and none of the command's work done (no sweep results, no run, no
    bench JSON, no soak directory; check_driver would wait for a driver)."""
    v = precheck.verdict(module, [a.format(tmp=tmp_path) for a in argv])
    assert v.outcome == "checkpoint", v
    assert not (tmp_path / "s" / "sweep.csv").exists()
    assert not (tmp_path / "r" / "run.csv").exists()
    assert not (tmp_path / "b.json").exists()
    assert not (tmp_path / "soak").exists()
