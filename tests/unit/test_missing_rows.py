"""scripts/run in real time: a state sample the recording (or the launcher's logger) never
received cannot be a row of run.csv; the run then says so in one line instead of writing a
shorter file silently (issue 12: a real-time run.csv never drops samples unmarked)."""
import pytest

from flexarm_tools.ops.launcher import missing_rows_warning

pytestmark = pytest.mark.unit


def test_complete_run_says_nothing():
    assert missing_rows_warning(25001, 25001, {"joint_states": 25001}, "run.mcap") is None


def test_missing_samples_named_with_counts():
    line = missing_rows_warning(9874, 25001, {"joint_states": 10552, "elastic_states": 9944},
                                "run.mcap")
    assert line.startswith("WARNING: run.csv has 9874 of the 25001 rows expected")
    assert "run.mcap" in line and "joint_states 10552" in line and "elastic_states 9944" in line
    assert "\n" not in line
