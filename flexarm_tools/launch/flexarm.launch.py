"""ros2 launch flexarm_tools flexarm.launch.py [scenario:=NAME|PATH] [mode:=lockstep|realtime]
[rate:=HZ] [discretization:=direct|sampled] [law:=3.1|3.2] [duration:=S] [out:=DIR]
[record:=false|true] [domain_id:=N] [sensors:=NAME|FILE] [controller_rate:=HZ]

The plant and the controller (and, with record:=true, the recorder) for a regular ROS 2 Jazzy
install, with the arguments of scripts/run (an empty value or 0 = the scenario's, as an option
left out there). Like scripts/run it resolves the scenario with the overrides once (an invalid
value is refused before any node starts), writes what the nodes get to DIR/params.yaml and the
resolved scenario to DIR/scenario.yaml (recorded into DIR/run.mcap with record:=true), and ends
when the plant finishes its `duration`: the plant's exit shuts the launch down, which stops the
controller and the recorder (SIGINT, clean). ROS_DOMAIN_ID: domain_id:=N, else the exported one,
else ROS's default 0. sensors:=ideal|realistic|FILE: the plant publishes sensor readings and
the estimator node turns them into the states the controller reads (as scripts/run --sensors).
controller_rate:=HZ: the controller slower than the plant (multi-rate, real time only; its
``rate`` parameter), as scripts/run --controller-rate, with its default (in real time the
highest rate <= 500 Hz that is a whole number of plant periods) and its check.

There is no ros2 launch on PyPI, so this file cannot run in the pip-only setup: scripts/run is
the tested launcher with the same nodes and parameters (tests/unit/test_launch_file.py expands
this file against scripts/run's parameters). To drive a real arm, leave out the plant and start
the arm's driver instead (docs/hardware.md).
"""
from pathlib import Path

from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, LogInfo, OpaqueFunction, RegisterEventHandler,
                            SetEnvironmentVariable, Shutdown)
from launch.event_handlers import OnProcessExit
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

# name, default, description, choices: the options of scripts/run ('' = the scenario's value)
ARGUMENTS = (
    ('scenario', 'paper-3.2-sine', 'scenario name (paper-3.1-constant ...) or scenario YAML path',
     None),
    ('mode', 'lockstep', 'lockstep (deterministic, equals scripts/simulate) or realtime',
     ['lockstep', 'realtime']),
    ('rate', '', 'control rate in Hz (empty: the scenario\'s)', None),
    ('discretization', '', 'direct or sampled (empty: the scenario\'s)',
     ['', 'direct', 'sampled']),
    ('law', '', 'control law 3.1 or 3.2 (empty: the scenario\'s)', ['', '3.1', '3.2']),
    ('duration', '', 'simulated time in s; the plant stops after it (empty: the scenario\'s)',
     None),
    ('out', 'flexarm_run', 'run directory: params.yaml, scenario.yaml, run.mcap', None),
    ('record', 'false', 'record every topic into DIR/run.mcap (the recorder node)',
     ['true', 'false']),
    ('domain_id', '', 'ROS_DOMAIN_ID of the nodes (empty: the exported one, else 0)', None),
    ('sensors', '', 'sensor file (ideal, realistic or a YAML path): run the controller on the '
     'estimator\'s states (empty: on the true state)', None),
    ('controller_rate', '', 'the controller\'s rate in Hz, a whole number of plant periods '
     '(multi-rate, real time only; empty: scripts/run\'s default, in real time the highest '
     'such rate <= 500 Hz, in lock-step the plant\'s rate)', None),
)


def _number(name, text):
    try:
        return float(text)
    except ValueError:
        raise ValueError(f'launch argument {name}:={text!r}: expected a number') from None


def _nodes(context):
    """The nodes for the given arguments (scripts/run's resolution and parameters)."""
    from flexarm_msgs_cfg import contract
    from flexarm_msgs_cfg.scenario import load_scenario
    from flexarm_tools.ops.launcher import (controller_rate_error, controller_rate_for,
                                            write_params)
    from flexarm_tools.sim.observer import make_observer
    from flexarm_tools.recording.runfiles import write_scenario

    arg = {name: LaunchConfiguration(name).perform(context).strip()
           for name, *_ in ARGUMENTS}
    scen = load_scenario(arg['scenario']).with_overrides(
        duration=_number('duration', arg['duration']) if arg['duration'] else None,
        rate_hz=_number('rate', arg['rate']) if arg['rate'] else None,
        discretization=arg['discretization'] or None, law=arg['law'] or None)
    # the controller's rate: scripts/run's default and check (the plant keeps the rate)
    rate = scen.controller.rate_hz
    crate = controller_rate_for(arg['mode'], rate, _number('controller_rate',
                                                           arg['controller_rate'])
                                if arg['controller_rate'] else None,
                                scen.controller.discretization)
    why = controller_rate_error(crate, rate, arg['mode'], rate_name='rate')
    if why:
        raise ValueError(f"launch argument controller_rate:={arg['controller_rate'] or crate!r}: "
                         f"{why}")
    sensors = arg['sensors'] or None
    if sensors:
        make_observer(sensors, scen)     # the file and its observability, before any node
    record = arg['record'].lower() == 'true'
    out = Path(arg['out']).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    params = out / 'params.yaml'
    # the plant starts when the controller and (when recording) the recorder subscribe
    write_params(params, scen, arg['mode'], {'min_subscribers': 2 if record else 1}, sensors,
                 crate)
    scenario_file = write_scenario(out, scen)

    actions = []
    if arg['domain_id']:
        if not arg['domain_id'].isdigit() or int(arg['domain_id']) > 232:
            raise ValueError(f"launch argument domain_id:={arg['domain_id']!r}: must be an "
                             'integer in 0..232')
        actions.append(SetEnvironmentVariable('ROS_DOMAIN_ID', arg['domain_id']))
    if record:
        actions.append(Node(package='flexarm_tools', executable='recorder_node',
                            name='flexarm_recorder', output='screen',
                            arguments=['-o', str(out / 'run.mcap'),
                                       '--scenario', str(scenario_file)]))
    remappings = []
    if sensors:   # the controller, unchanged, reads the estimator's states
        actions.append(Node(package='flexarm_controller', executable='estimator_node',
                            name='flexarm_estimator', parameters=[str(params)],
                            output='screen'))
        remappings = [(contract.JOINT_STATES, 'flexarm/estimate/joint_states'),
                      (contract.ELASTIC_STATES, 'flexarm/estimate/elastic_states')]
    controller = Node(package='flexarm_controller', executable='controller_node',
                      name='flexarm_controller', parameters=[str(params)],
                      remappings=remappings, output='screen')
    plant = Node(package='flexarm_plant', executable='plant_node', name='flexarm_plant',
                 parameters=[str(params)], output='screen')
    actions += [
        controller,
        plant,
        # a finished plant (its duration done, or a failure) ends the launch: the controller
        # and the recorder are stopped (SIGINT) instead of idling on
        RegisterEventHandler(OnProcessExit(
            target_action=plant,
            on_exit=[LogInfo(msg='flexarm_plant finished: shutting down'),
                     Shutdown(reason='flexarm_plant finished')])),
    ]
    return actions


def generate_launch_description():
    declared = [DeclareLaunchArgument(name, default_value=default, description=text,
                                      **({'choices': choices} if choices else {}))
                for name, default, text, choices in ARGUMENTS]
    return LaunchDescription(declared + [OpaqueFunction(function=_nodes)])
