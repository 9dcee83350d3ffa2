"""scripts/ros2run's first-use check (flexarm_tools/precheck.py): the scenario file a node is
given, checked before the minutes of setup, as scripts/simulate and scripts/run check theirs.

    python -m flexarm_tools.precheck flexarm_tools.ops.node_args PKG EXE [--ros-args ...]

A node takes its scenario from the parameter ``scenario`` (``-p scenario:=FILE`` or a
``--params-file``, whose ``ros__parameters`` of any node entry count, namespaced ones too). Without rclpy, which the
light check environment lacks, this reads those the way rcl does for the one parameter and
loads the file with the scenario loader the node uses: a misspelled key or an angle without a
unit is the same one line, exit code 2. Anything else (the other parameters, their ranges) is
left to the node, which checks them at start-up."""
from __future__ import annotations

import sys

from flexarm_msgs_cfg.params import (ParameterError, load_ros_parameters_file, ros_arguments,
                                     ros_parameter_entries)


def scenario_argument(args: list[str]) -> str | None:
    """The ``scenario`` parameter among ROS arguments (the last given wins, as in rcl); None
    if none is given. A ``--params-file`` that is not a ROS 2 parameters file is refused
    (`load_ros_parameters_file`), as the node refuses it."""
    found = None
    for kind, value in ros_arguments(args):
        if kind == "-p":
            name, _, value = value.partition(":=")
            if name == "scenario":
                found = value
        else:
            for _, params in ros_parameter_entries(load_ros_parameters_file(value)):
                if "scenario" in params:
                    found = str(params["scenario"])
    return found


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pkg = argv[0] if argv else "ros2run"
    try:
        name = scenario_argument(argv[2:])
        if name:
            from flexarm_msgs_cfg.scenario import load_scenario
            load_scenario(name)
    except ParameterError as exc:
        print(f"{pkg}: invalid parameter: {exc}", file=sys.stderr)
        return 2
    from ..precheck import checkpoint
    checkpoint()
    return 0


if __name__ == "__main__":
    sys.exit(main())
