"""The controller is a managed node: it commands only while active (real nodes over DDS).

Planner, controller (``autostart:=false``) and our plant in realtime; the test's collector
calls the controller's lifecycle services (lifecycle_msgs/ChangeState, GetState) as
``ros2 lifecycle set`` does, and watches /effort_controller/commands. And the node's side of
the tracking guard, in process.
"""
from __future__ import annotations

import time

import pytest

from rosfixtures import write_params

from excavator_control.messages import codec
from excavator_control.core import interfaces as itf
from excavator_control.core.params import load_preset

pytestmark = [pytest.mark.dds, pytest.mark.slow]


def _call(node, srv_type, name: str, request, timeout: float = 10.0):
    client = node.node.create_client(srv_type, name)
    assert client.wait_for_service(timeout_sec=timeout), f'{name} not offered'
    future = client.call_async(request)
    t_end = time.monotonic() + timeout
    while not future.done():
        assert time.monotonic() < t_end, f'{name}: no answer in {timeout} s'
        time.sleep(0.01)
    return future.result()


def _transition(node, transition_id: int) -> bool:
    from lifecycle_msgs.srv import ChangeState
    req = ChangeState.Request()
    req.transition.id = transition_id
    return _call(node, ChangeState, '/controller/change_state', req).success


def _state(node) -> str:
    from lifecycle_msgs.srv import GetState
    return _call(node, GetState, '/controller/get_state', GetState.Request()).current_state.label


def test_controller_commands_only_while_active(procs, collector):
    from lifecycle_msgs.msg import Transition
    from std_msgs.msg import Float64MultiArray
    cfg = load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': 0.002,
                                    'loop.duration': 60.0})
    cmds = collector.record(itf.COMMANDS, Float64MultiArray)
    collector.start()
    config, extra = write_params(procs.tmp, cfg, recorders=())
    nodes = {'planner': procs.node('planner', cfg, config, extra),
             'controller': procs.node('controller', cfg, config, extra,
                                      ['-p', 'autostart:=false']),
             'plant': procs.node('plant', cfg, config, extra, ['-p', 'sync.republish:=0.2'])}
    assert _state(collector) == 'unconfigured'
    time.sleep(1.5)
    assert not cmds, 'an unconfigured controller commanded'
    assert _transition(collector, Transition.TRANSITION_CONFIGURE)
    assert _state(collector) == 'inactive'
    time.sleep(1.0)
    assert not cmds, 'an inactive controller commanded'
    assert _transition(collector, Transition.TRANSITION_ACTIVATE)
    assert _state(collector) == 'active'
    collector.wait_until(lambda: len(cmds) > 200, 10.0, 'commands of the active controller')
    assert all(codec.answer_stamp(c) is not None or codec.is_hold_output(c) for c in cmds)
    assert _transition(collector, Transition.TRANSITION_DEACTIVATE)
    assert _state(collector) == 'inactive'
    time.sleep(0.2)                    # what was in flight
    n = len(cmds)
    time.sleep(1.0)
    assert len(cmds) == n, f'{len(cmds) - n} commands after deactivation'
    assert procs.stop(nodes['controller']) == 0
    report = nodes['controller'].json_line('controller: done ')
    assert report['lifecycle'] == 'inactive' and report['activations'] == 1
    assert report['inactive_states'] > 0 and report['answered'] > 200


def test_the_tracking_guard_of_a_node_holds_with_the_reason():
    """In process (no DDS delivery): guard.error_max 0.01 rad, 3 periods; states at the
    plant's initial pose, 0.04 rad off the plan's first point: the third is answered with the
    hold torque and the HOLD names the joint."""
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions
    from excavator_control.core.controller import build_plan
    from excavator_control.messages.codec import encoder
    from excavator_control.nodes.controller import ControllerNode
    cfg = load_preset('paper_smc')
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = ControllerNode('controller_guard', context=ctx, parameter_overrides=[
        Parameter('guard.error_max', value=[0.01, 0.01, 0.01]),
        Parameter('guard.periods', value=3)])
    try:
        node.core.set_trajectory(build_plan(cfg).trajectory)
        enc = encoder('joint_state', tuple(cfg.controller.joints), (3, 3, 3))
        for k in range(5):
            node._on_state(enc.encode(k * 1_000_000, cfg.plant.initial_position, (0.0,) * 3,
                                      (0.0,) * 3))
        report = node.report()
        assert report['answered'] == 2 and report['hold_answered'] == 3, report
        assert report['guard_holds'] == 1 and report['supervisor'] == 'hold'
        assert report['reason'].startswith('tracking guard: joint 0 tracking error')
        assert report['hold_events'][-1]['stamp_ns'] == 2_000_000
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
