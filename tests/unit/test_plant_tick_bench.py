"""scripts/bench's `plant_tick_us` measures the path it names: every tick's feedback command
is taken and applied (no missed period), the arm follows the law (no plant error), and every
tick is timed. Times are measurements, not asserted."""
from __future__ import annotations

import math

from flexarm_tools.ops.bench import plant_tick_us


def test_plant_tick_bench_runs_the_feedback_path_of_every_tick():
    res = plant_tick_us(n=60, warm=10)     # raises if a command was missed or rejected
    assert res["plant_tick_ticks"] == 60
    for key in ("plant_tick_us_median", "plant_tick_us_p99", "plant_tick_us_mean"):
        assert math.isfinite(res[key]) and res[key] > 0
    assert res["plant_tick_us_p99"] >= res["plant_tick_us_median"]
