"""ros2 launch flexarm_tools flexarm.launch.py [scenario:=NAME|PATH] [mode:=lockstep|realtime]
[record:=true|false] [bag:=run.mcap]

The plant, the controller and (by default) the recorder, for a regular ROS 2 Jazzy install.
There is no ros2 launch on PyPI, so this file cannot run in the pip-only setup: scripts/run is the
tested launcher with the same nodes and parameters (it also waits until the recorder has
subscribed before the plant starts, so the recording has the first sample; here the plant's
min_subscribers: 2 does the same). To drive a real arm, leave out the plant and start the
arm's driver instead (docs/hardware.md).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node


def generate_launch_description():
    scenario = LaunchConfiguration('scenario')
    mode = LaunchConfiguration('mode')
    record = LaunchConfiguration('record')
    common = {'scenario': scenario, 'mode': mode}
    return LaunchDescription([
        DeclareLaunchArgument('scenario', default_value='paper-3.2-sine',
                              description='scenario name or scenario YAML path'),
        DeclareLaunchArgument('mode', default_value='lockstep',
                              description='lockstep or realtime'),
        DeclareLaunchArgument('record', default_value='true', description='record run.mcap'),
        DeclareLaunchArgument('bag', default_value='run.mcap', description='MCAP output file'),
        Node(package='flexarm_tools', executable='recorder_node', name='flexarm_recorder',
             arguments=['-o', LaunchConfiguration('bag')], output='screen',
             condition=IfCondition(record)),
        Node(package='flexarm_controller', executable='controller_node',
             name='flexarm_controller', parameters=[common], output='screen'),
        Node(package='flexarm_plant', executable='plant_node', name='flexarm_plant',
             parameters=[{**common, 'min_subscribers': PythonExpression(
                 ["2 if '", record, "' == 'true' else 1"])}], output='screen'),
    ])
