"""The topic contract of the loop: names, ROS message types, and what each field carries.

This is the contract a real machine's bridge implements (see README, "Interfaces", and
docs/BRIDGE.md). It names types as strings only, so offline tools (bag writer, analysis) and
the nodes share it without importing rclpy.

Names are *relative* (``joint_states``, ``controller/reference``, as ros2_control's
``joint_states`` and ``~/commands``): a node resolves them in its namespace, so
``--ros-args -r __ns:=/excavator1`` (``excavator run --namespace excavator1``) moves a whole
loop to ``/excavator1/joint_states`` ...; without a namespace they are ``/joint_states``
.... :func:`resolve` is that resolution (a bag holds the resolved names), and
:func:`split_namespace` finds the relative name and namespace of a resolved one. Only
``/diagnostics`` is absolute: one diagnostics aggregator reads every node of every loop on
the host (diagnostic_updater's convention), and each status names its node.

Time: every stamp is the plant's time (simulated, or the machine's clock), as
integer nanoseconds in ``header.stamp``; :func:`stamp_seconds` is the one
conversion to float seconds used everywhere, so the DDS loop and the offline
run do the same arithmetic bit for bit.

Derived signals are not published but computed by the analysis from the
recording and the recorded configuration, the same way for offline and DDS
runs: the tracking error e = θd - θ (from joint_states and controller/reference)
and the model error E (Eq. 4) from the recorded state, reference and the run's
parameters (the configuration travels with the loop: :data:`CONTROLLER_CONFIG`,
:data:`PLANT_CONFIG`).
"""
from __future__ import annotations


JOINT_STATES = 'joint_states'                  # plant -> all: sensor_msgs/JointState
COMMANDS = 'effort_controller/commands'        # controller -> plant: std_msgs/Float64MultiArray
# planner -> controller: trajectory_msgs/JointTrajectory (reliable, transient_local)
TRAJECTORY = 'planner/joint_trajectory'
#: controller -> all: the trajectory the controller tracks (latched): the plan as placed in the
#: states' clock (a plan stamped 0 at activation in realtime), again at each replacement
CONTROLLER_TRAJECTORY = 'controller/joint_trajectory'
REFERENCE = 'controller/reference'             # JointState: position θd, velocity θ̇d, effort θ̈d
# JointState: position s, velocity ∫s dt, effort the compensation (switching) term
SLIDING = 'controller/sliding'
# JointState: position Ks, effort τm (the nominal-model torque)
GAINS = 'controller/gains'
SOIL = 'plant/soil_force'                      # geometry_msgs/Vector3Stamped: x F, y Ft, z Fn [N]
#: std_msgs/String, latched, by the controller: its parameters as a ROS 2 parameter file (the
#: machine, soil, loop, planner and controller sections, in the form of
#: ``RunConfig.to_ros_yaml``), published at start and again on every parameter change
CONTROLLER_CONFIG = 'controller/config'
#: std_msgs/String, latched, by the simulated plant: its ``plant`` section (the plant truth the
#: analysis needs for E; a machine's bridge has none)
PLANT_CONFIG = 'plant/config'
#: std_msgs/String of bags recorded before the configuration travelled with the loop (the
#: whole run's YAML, written by the recorder): read by the analysis, published by no node
RUN_CONFIG = 'run/config'
CLOCK = 'clock'                                # rosgraph_msgs/Clock (lockstep; the plant)
DIAGNOSTICS = '/diagnostics'                   # diagnostic_msgs/DiagnosticArray (absolute)
#: std_msgs/Bool -> controller: true = HOLD at once, false = released (left on a valid state)
ESTOP = 'emergency_stop'
#: std_msgs/UInt64, latched, on ``<recorder node>/progress`` (the recorder's ``~/progress``):
#: how many states the recorder has taken: the fewest of joint_states, plant/soil_force and
#: the controller's answers (HOLD answers too; ``recorder.PROGRESS_TOPICS``). A lockstep plant
#: holds the loop while a recorder of its ``sync.wait_for`` lags more than ``sync.recorder_lag``.
PROGRESS = 'progress'
#: label of ``layout.dim[0]`` of the controller's HOLD output: a command that answers no
#: state (a lockstep plant and the analysis skip it; a machine applies it like any command)
HOLD_LABEL = 'hold'
#: ``layout.dim[0].label`` of a command that answers a state: ``'answer '`` and the answered
#: state's stamp in ns, 19 digits (:func:`answer_label`). A lockstep plant applies only the
#: answer to the state it waits for, so a foreign or stale command cannot move its time; a
#: machine's effort controller ignores the layout; the analysis pairs each answer with the
#: state it answers. Size and stride are 3 (a 1-D array).
ANSWER_PREFIX = 'answer '

TOPIC_TYPES: dict[str, str] = {
    JOINT_STATES: 'sensor_msgs/msg/JointState',
    COMMANDS: 'std_msgs/msg/Float64MultiArray',
    TRAJECTORY: 'trajectory_msgs/msg/JointTrajectory',
    CONTROLLER_TRAJECTORY: 'trajectory_msgs/msg/JointTrajectory',
    REFERENCE: 'sensor_msgs/msg/JointState',
    SLIDING: 'sensor_msgs/msg/JointState',
    GAINS: 'sensor_msgs/msg/JointState',
    SOIL: 'geometry_msgs/msg/Vector3Stamped',
    CONTROLLER_CONFIG: 'std_msgs/msg/String',
    PLANT_CONFIG: 'std_msgs/msg/String',
}
#: Types of topics no node of the loop publishes any more but older bags hold.
LEGACY_TYPES: dict[str, str] = {RUN_CONFIG: 'std_msgs/msg/String'}

#: Topics recorded by default (the recorder and the offline run write these).
RECORDED = tuple(TOPIC_TYPES)
#: Topics with one message per state in a lockstep run.
PER_STEP = (JOINT_STATES, COMMANDS, REFERENCE, SLIDING, GAINS, SOIL)
#: Topics published latched (reliable + transient_local, depth 1).
LATCHED = (TRAJECTORY, CONTROLLER_TRAJECTORY, CONTROLLER_CONFIG, PLANT_CONFIG, RUN_CONFIG)
#: History depth of the per-step streams' writers (reliable, volatile). A reader's DDS layer
#: acknowledges what it has received even while its Python thread is busy, so the writers
#: need not hold more.
STREAM_DEPTH = 1000


def progress_topic(node_name: str) -> str:
    """The progress topic of the recorder named ``node_name`` (see :data:`PROGRESS`),
    relative: in the namespace of whoever resolves it (the recorder's ``~/progress``)."""
    return f'{node_name}/{PROGRESS}'


def normalize_namespace(namespace: str | None) -> str:
    """``'excavator1'``, ``'/excavator1/'`` -> ``'/excavator1'``; ``''``, ``'/'`` -> ``'/'``.
    ValueError for a name ROS refuses (tokens of letters, digits and ``_``, not starting with
    a digit, no ``//``)."""
    ns = (namespace or '').strip()
    parts = [p for p in ns.strip('/').split('/')] if ns.strip('/') else []
    for p in parts:
        if not p or not (p[0].isalpha() or p[0] == '_') or \
                not all(c.isalnum() or c == '_' for c in p) or not p.isascii():
            raise ValueError(f'namespace {namespace!r}: each part must be letters, digits and '
                             "'_', not starting with a digit (e.g. excavator1)")
    return '/' + '/'.join(parts)


def resolve(name: str, namespace: str | None = '/') -> str:
    """The resolved name of topic ``name`` in ``namespace``, as a node there (and a bag)
    names it: a relative name is put under the namespace, an absolute one is kept."""
    if name.startswith('/'):
        return name
    ns = normalize_namespace(namespace)
    return f'{ns}/{name}' if ns != '/' else f'/{name}'


def split_namespace(topic: str, names: tuple[str, ...] | list[str] = RECORDED
                    ) -> tuple[str, str] | None:
    """``(namespace, relative name)`` of a resolved ``topic`` that ends with one of ``names``
    (``'/excavator1/joint_states'`` -> ``('/excavator1', 'joint_states')``), else None. The
    longest matching name wins."""
    for rel in sorted(names, key=len, reverse=True):
        if topic == f'/{rel}':
            return '/', rel
        if topic.endswith(f'/{rel}') and topic.startswith('/'):
            ns = topic[:-len(rel) - 1]
            if ns and ns != '/':
                return ns, rel
    return None


NS_PER_S = 1_000_000_000


def stamp_seconds(sec: int, nanosec: int) -> float:
    """The one conversion of a stamp to float seconds."""
    return (sec * NS_PER_S + nanosec) / NS_PER_S


def ns_seconds(ns: int) -> float:
    """Integer nanoseconds to float seconds (same arithmetic as :func:`stamp_seconds`)."""
    return ns / NS_PER_S


def seconds_ns(t: float) -> int:
    """Float seconds to integer nanoseconds, rounded to the nearest."""
    return int(round(t * NS_PER_S))


def split_ns(ns: int) -> tuple[int, int]:
    """Integer nanoseconds to (sec, nanosec) of a builtin_interfaces/Time."""
    return divmod(ns, NS_PER_S)


def answer_label(t_ns: int) -> str:
    """The label of the answer to the state stamped ``t_ns`` (0 <= t_ns < 1e19)."""
    return f'{ANSWER_PREFIX}{t_ns:019d}'
