"""The plant node's sensor mode (issue 9): the simulated sensors' readings as standard messages.

| channel | topic | type | field |
|---|---|---|---|
| joint encoders | flexarm/sensors/joint_encoders | sensor_msgs/JointState | position (joint1, joint2; raw, with the encoders' zero offset) |
| tip deflection of link i | flexarm/sensors/link{i}_tip_deflection | geometry_msgs/PointStamped | point.y [m] in frame link{i}_base (lateral, at the tip) |
| tip slope of link i | flexarm/sensors/link{i}_tip_slope | geometry_msgs/Vector3Stamped | vector.z [rad] |
| tip gyro of link i | flexarm/sensors/link{i}_tip_gyro | sensor_msgs/Imu | angular_velocity.z [rad/s], angular_velocity_covariance[8] = the channel's variance, orientation and acceleration covariances [0] = -1 (not provided) |

header.stamp = the time the sensor read the arm (the state's stamp); a message is published at
the first state sample at or after its arrival (stamp + latency). The readings come from the
ROS-free `sensors.SensorStream` of the driver (`driver_estimate.DriverEstimate`: the driver's own
estimator reads the same ones); this module only fills messages, serialized from templates
(`cdr.JointStateCodec`, `cdr.StampedDoublesCodec`: per message the stamp and the reading; with
rclpy message objects the five readings of a sample cost ~0.5 ms of the plant's 1 ms tick).
"""
from __future__ import annotations

from flexarm_msgs_cfg import cdr
from flexarm_msgs_cfg.sensor_config import channel_topic

_TYPE_NAMES = {"encoders": "sensor_msgs/msg/JointState",
               "tip_deflection": "geometry_msgs/msg/PointStamped",
               "tip_slope": "geometry_msgs/msg/Vector3Stamped",
               "tip_gyros": "sensor_msgs/msg/Imu"}


def _template(group: str, variance: float) -> list:
    """The float64 fields after the header of a link sensor's message, the reading's left 0."""
    if group != "tip_gyros":
        return [0.0] * 3
    # orientation (x, y, z, w = 1: the message's default), its covariance [0] = -1 (not
    # provided), angular velocity, its covariance [8] = the channel's variance, linear
    # acceleration, its covariance [0] = -1 (not provided)
    return ([0.0, 0.0, 0.0, 1.0] + [-1.0] + [0.0] * 8 + [0.0] * 3 + [0.0] * 8 + [variance]
            + [0.0] * 3 + [-1.0] + [0.0] * 8)


class SensorPublisher:
    """Publishers of every channel (`sensor_config.Channel`, the sensor stream's) on ``node``;
    ``publish(samples)`` per state sample with the readings that have arrived by it."""

    def __init__(self, node, channels, qos):
        from geometry_msgs.msg import PointStamped, Vector3Stamped
        from sensor_msgs.msg import Imu, JointState
        self.channels = list(channels)
        types = {"encoders": JointState, "tip_deflection": PointStamped,
                 "tip_slope": Vector3Stamped, "tip_gyros": Imu}
        self.pubs = {}
        self._codec = {}              # channel index -> (publisher, codec)
        for k, c in enumerate(self.channels):
            topic = channel_topic(c)
            if topic not in self.pubs:
                self.pubs[topic] = node.create_publisher(types[c.group], topic, qos)
            if c.group != "encoders":
                self._codec[k] = (self.pubs[topic], cdr.StampedDoublesCodec(
                    _TYPE_NAMES[c.group], f"link{c.index + 1}_base",
                    _template(c.group, c.variance)))
        enc = [c for c in self.channels if c.group == "encoders"]
        self._encoders = None
        if enc:
            self._encoders = (self.pubs[channel_topic(enc[0])], cdr.JointStateCodec(
                [f"joint{c.index + 1}" for c in enc], ("position",)))
        self.published = 0

    def publish(self, samples) -> None:
        for s in samples:
            if s.group == "encoders":
                pub, codec = self._encoders
                pub.publish(codec.encode(s.stamp_ns, position=s.values))
                self.published += 1
                continue
            for k, v in zip(s.channels.tolist(), s.values.tolist()):
                pub, codec = self._codec[k]
                pub.publish(codec.encode(s.stamp_ns, v))
                self.published += 1
