"""node_support.ros_now_ns reads the node's ROS clock: the system clock while no time source
overrides it, the override's time (use_sim_time with /clock) while one does, and it follows a
switch at run time."""
from __future__ import annotations

import pytest

rclpy = pytest.importorskip("rclpy")


def test_ros_now_follows_the_ros_clock_and_its_override(ros_domain_id):
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.time import Time

    from flexarm_msgs_cfg.node_support import ros_now_ns
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        node = Node("clock_probe", context=ctx, enable_rosout=False)
        clock = node.get_clock()
        now = ros_now_ns(node)
        before = clock.now().nanoseconds
        ours = now()
        after = clock.now().nanoseconds
        assert before <= ours <= after            # rclpy's own reading brackets ours
        # what a time source does with use_sim_time and a /clock message
        node.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, True)])
        assert clock.ros_time_is_active
        clock.set_ros_time_override(Time(nanoseconds=123_000_000_007))
        assert now() == clock.now().nanoseconds == 123_000_000_007
        node.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, False)])
        assert not clock.ros_time_is_active
        before = clock.now().nanoseconds
        ours = now()
        assert before <= ours <= clock.now().nanoseconds and ours > 10 ** 18   # wall time again
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
