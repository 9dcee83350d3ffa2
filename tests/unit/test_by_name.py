"""The one reorder-by-name (flexarm_msgs_cfg.cdr.index_by_name / reorder_by_name) and its users."""
import numpy as np
import pytest

from flexarm_msgs_cfg import cdr

J = ("joint1", "joint2")


def test_any_order_is_mapped_by_name():
    assert cdr.index_by_name(J, J) is None
    assert cdr.reorder_by_name(("joint2", "joint1"), [2.0, 1.0], J).tolist() == [1.0, 2.0]
    extra = ("elbow", "joint2", "wrist", "joint1")
    assert cdr.reorder_by_name(extra, [9.0, 2.0, 8.0, 1.0], J).tolist() == [1.0, 2.0]


@pytest.mark.parametrize("names, values, exact, error, text", [
    (("joint1", "joint1"), [1.0, 2.0], False, cdr.NamesError, "duplicate"),
    (("joint1", "elbow"), [1.0, 2.0], False, cdr.NamesError, "lack ['joint2']"),
    (("joint2", "joint1", "elbow"), [1.0, 2.0, 3.0], True, cdr.NamesError, "exactly"),
    (("joint2", "joint1"), [1.0], False, cdr.LengthError, "1 values for 2 names"),
    (J, [1.0, 2.0, 3.0], False, cdr.LengthError, "3 values for 2 names"),
])
def test_bad_names_or_lengths_raise_typed_errors(names, values, exact, error, text):
    with pytest.raises(error) as exc:
        cdr.reorder_by_name(names, values, J, exact=exact)
    assert isinstance(exc.value, cdr.CdrError) and text in str(exc.value)


def test_codec_select_uses_it():
    codec = cdr.JointStateCodec(J, ("position", "velocity"))
    rec = cdr.decode_joint_state(cdr.encode_joint_state(5, ("joint2", "x", "joint1"),
                                                        [2.0, 0.0, 1.0], [20.0, 0.0, 10.0]))
    stamp, f = codec.select(rec)
    assert stamp == 5 and f["position"].tolist() == [1.0, 2.0]
    assert f["velocity"].tolist() == [10.0, 20.0]
    bad = cdr.decode_joint_state(cdr.encode_joint_state(5, ("joint2", "joint1"), [2.0, 1.0],
                                                        [1.0]))
    with pytest.raises(cdr.LengthError, match="velocity"):
        codec.select(bad)


def test_command_guard_uses_it():
    from flexarm_plant.command_guard import CommandGuard
    g = CommandGuard(J, (30.0, 10.0), 10_000_000)
    assert g.validate(("joint2", "joint1"), [2.0, 1.0]) == (True, None, [1.0, 2.0])
    assert g.validate(("joint2", "joint1", "joint3"), [2.0, 1.0, 0.0])[1].reason == "names"
    assert g.validate(("joint2", "joint1"), [2.0])[1].reason == "length"
    assert np.isfinite(g.validate(J, [1.0, 2.0])[2]).all()
