"""Planner, controller, plant and recorder with the run's parameter file (ROS 2 launch).

For a full ROS 2 install (launch_ros)::

    ros2 launch excavator_control excavator.launch.py preset:=paper_asmc mode:=lockstep \
        out:=runs/launch-asmc record:=true [namespace:=excavator1]

The same nodes, parameters and environment as ``excavator run`` (which needs no
launch_ros and adds progress, shutdown and a summary): ``out/config.yaml``
(``RunConfig.to_ros_yaml()``) and ``out/nodes.yaml`` (task for controller and plant,
start-up sync), ``use_sim_time`` in lockstep for controller and recorder, DDS on loopback
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless set). The run ends when the plant
exits. ``namespace:=NS`` puts every node (and so every topic, the plant's ``clock`` too) under
``/NS``, with rclpy's ``/clock`` remapped to it and the parameter files' node sections under
the nodes' full names (``out/node_config.yaml``, as ``excavator run --namespace``).
"""
import os
import time
from pathlib import Path

from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, EmitEvent, OpaqueFunction,
                            RegisterEventHandler, SetEnvironmentVariable)
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from excavator_control.core.interfaces import normalize_namespace
from excavator_control.nodes.rosenv import ensure_ros_env
from excavator_control.tools.launcher import namespaced_params
from excavator_control.core.params import load_preset
from excavator_control.nodes.ros_params import extra_params_yaml


def _nodes(context, *args, **kwargs):
    preset = LaunchConfiguration('preset').perform(context)
    mode = LaunchConfiguration('mode').perform(context)
    record = LaunchConfiguration('record').perform(context).lower() in ('1', 'true', 'yes')
    out = Path(LaunchConfiguration('out').perform(context)
               or f'runs/launch-{preset}-{time.strftime("%Y%m%d-%H%M%S")}')
    ns = normalize_namespace(LaunchConfiguration('namespace').perform(context))
    cfg = load_preset(preset, {'loop.mode': mode} if mode else {})
    out.mkdir(parents=True, exist_ok=True)
    config, extra = out / 'config.yaml', out / 'nodes.yaml'
    config.write_text(cfg.to_ros_yaml())
    extra.write_text(namespaced_params(
        extra_params_yaml(cfg, recorders=('recorder',) if record else ()), ns))
    node_config = config
    if ns != '/':
        node_config = out / 'node_config.yaml'
        node_config.write_text(namespaced_params(config.read_text(), ns))
    where = {} if ns == '/' else {'namespace': ns, 'remappings': [('/clock', 'clock')]}
    sim = [{'use_sim_time': cfg.loop.mode == 'lockstep'}]    # controller (see SIM_TIME_NODES)
    env = ensure_ros_env(dict(os.environ))
    actions = [SetEnvironmentVariable(k, env[k]) for k in
               ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'FASTRTPS_DEFAULT_PROFILES_FILE') if k in env]
    params = [str(node_config), str(extra)]
    plant = Node(package='excavator_control', executable='plant', name='plant',
                 parameters=params, output='screen', **where)
    actions += [
        Node(package='excavator_control', executable='planner', name='planner',
             parameters=params, output='screen', **where),
        Node(package='excavator_control', executable='controller', name='controller',
             parameters=params + sim, output='screen', **where),
        plant,
        RegisterEventHandler(OnProcessExit(target_action=plant, on_exit=[
            EmitEvent(event=Shutdown(reason='the plant finished'))])),
    ]
    if record:
        actions.append(Node(package='excavator_control', executable='recorder', name='recorder',
                            parameters=[{'output': str(out / 'bag'), 'storage': 'mcap',
                                         'use_sim_time': True}],
                            output='screen', **where))
    return actions


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument('preset', default_value='paper_smc',
                              description='preset in config/ or a YAML path'),
        DeclareLaunchArgument('mode', default_value='',
                              description="lockstep or realtime ('' = the preset's)"),
        DeclareLaunchArgument('record', default_value='true', description='start the recorder'),
        DeclareLaunchArgument('out', default_value='', description='output directory'),
        DeclareLaunchArgument('namespace', default_value='',
                              description="ROS namespace of the whole loop ('' = none)"),
        OpaqueFunction(function=_nodes),
    ])
