"""scripts/bench's sweep figures time runs, not failures: a task that fails gives its error row in
milliseconds, so a timing of failed rows would read as an excellent tasks/s and speedup."""
from __future__ import annotations

import pytest


class _NoCluster(Exception):
    """The bench went on to the clusters after the plain loop."""


def test_the_sweep_bench_refuses_to_time_failed_tasks(monkeypatch):
    from flexarm_tools.ops.bench import sweep_figures
    from flexarm_tools.sim import sweep, sweep_tasks
    real_execute = sweep.execute

    def missing_scenario(spec):
        raise FileNotFoundError(f"{spec['scenario']}.yaml: no such file")

    def cluster(workers=None):
        raise _NoCluster

    # every task fails as on a worker without the scenario file; no compiled run at all
    monkeypatch.setattr(sweep, "execute", lambda specs, on_result, client=None:
                        real_execute(specs, on_result, client, func=missing_scenario))
    monkeypatch.setattr(sweep, "local_cluster", cluster)
    monkeypatch.setattr(sweep_tasks, "warm_up", lambda: True)
    with pytest.raises(RuntimeError, match=r"8 of 8 tasks failed.*id 0: FileNotFoundError: "
                                           r"paper-3.2-constant.yaml: no such file"):
        sweep_figures(quick=True)


def test_a_group_that_cannot_measure_keeps_the_other_figures(monkeypatch, tmp_path, capsys):
    """scripts/bench: a group's RuntimeError (the refusal above) is one line naming the group,
    exit code 1, and the JSON still holds what the other groups measured (before: a traceback,
    and the minutes of figures measured before it were lost)."""
    import json

    from flexarm_tools.ops import bench

    def refused(quick):
        raise RuntimeError("8 of 8 tasks failed\n(the first, id 0: FileNotFoundError)")
    monkeypatch.setattr(bench, "sweep_figures", refused)
    monkeypatch.setattr(bench, "plant_tick_us", lambda n: {"plant_tick_us_median": 12.5})
    out = tmp_path / "b.json"
    code = bench.main(["--json", str(out), "--only", "plant", "--only", "sweep"])
    res = json.loads(out.read_text())
    err = capsys.readouterr().err
    assert code == 1 and res["plant_tick_us_median"] == 12.5
    assert res["not_measured"] == {"sweep": "8 of 8 tasks failed (the first, id 0: "
                                            "FileNotFoundError)"}
    assert err.count("\n") == 1 and "--only sweep not measured: 8 of 8 tasks failed" in err
    # a group that fails before others: they are measured still
    monkeypatch.setattr(bench, "plant_tick_us", refused)
    monkeypatch.setattr(bench, "sweep_figures", lambda quick: {"sweep_speedup": 1.8})
    assert bench.main(["--json", str(out), "--only", "plant", "--only", "sweep"]) == 1
    res = json.loads(out.read_text())
    assert res["sweep_speedup"] == 1.8 and list(res["not_measured"]) == ["plant"]
