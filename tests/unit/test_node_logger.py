"""node_support.NodeLogger: the nodes' log lines, handed to rcutils without rclpy's per-call
caller lookup, are the lines rclpy's own logger writes (severity, name, caller's function, file
and line, message), and the node's severity threshold still applies."""
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import rclpy
    from rclpy.logging import LoggingSeverity
    from rclpy.node import Node
    from flexarm_msgs_cfg.node_support import NodeLogger
    rclpy.init()
    node = Node("logger_probe", enable_rosout=False)
    ours, theirs = NodeLogger(node.get_logger()), node.get_logger()

    def speak(log, tag):
        log.info(f"info {tag}")        # the caller's function and line go into the line
        log.warning(f"warning {tag}")
        log.error(f"error {tag}")
        log.debug(f"debug {tag}")      # below the default INFO threshold: not written

    speak(theirs, "x")
    speak(ours, "x")
    node.get_logger().set_level(LoggingSeverity.ERROR)
    speak(ours, "after")
    node.destroy_node()
    rclpy.shutdown()
""")


def _lines():
    env = dict(os.environ, RCUTILS_CONSOLE_OUTPUT_FORMAT=(
        "{severity}|{name}|{function_name}|{file_name}|{line_number}|{message}"),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return [ln for ln in out.stderr.splitlines() if ln.count("|") == 5]


def test_same_lines_as_rclpy_logger():
    lines = _lines()
    theirs = [ln for ln in lines[:3]]
    ours = [ln for ln in lines[3:6]]
    assert [ln.split("|")[0] for ln in theirs] == ["INFO", "WARN", "ERROR"]
    assert ours == theirs, "NodeLogger wrote other lines than rclpy's logger"
    assert all(ln.split("|")[2] == "speak" for ln in ours)   # the caller, not the wrapper


def test_severity_threshold_applies():
    lines = _lines()
    assert not any(ln.endswith("debug x") for ln in lines)
    after = [ln for ln in lines if ln.endswith("after")]
    assert [ln.split("|")[0] for ln in after] == ["ERROR"]
