"""The topic contract of the loop (docs/BRIDGE.md): relative topic names and their ROS message
types as strings (no rclpy), the labels of the commands, and the one conversion of stamps
(integer ns) to seconds, so the DDS loop and the offline run do the same arithmetic bit for bit.
"""
from __future__ import annotations

from typing import Mapping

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
#: controller -> live view: sensor_msgs/JointState, the valid states it reads, as they came, at
#: most ``view.rate_hz`` per second of their stamps (best effort, keep last 1; not recorded)
JOINT_STATES_THROTTLE = 'controller/joint_states_throttle'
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
#: the line ``excavator live`` prints once its servers and readers exist
LIVE_READY = 'live: ready'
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
#: ``layout.dim[0].label`` of a command that answers a state: ``'answer '`` + its stamp in ns,
#: 19 digits (:func:`answer_label`); a lockstep plant applies only the answer to the state it
#: waits for, the analysis pairs answers with states, a machine ignores it. Size, stride 3.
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
#: Topics published latched (reliable + transient_local, depth 1).
LATCHED = (TRAJECTORY, CONTROLLER_TRAJECTORY, CONTROLLER_CONFIG, PLANT_CONFIG, RUN_CONFIG)
#: History depth of the per-step streams' writers (reliable, volatile). A reader's DDS layer
#: acknowledges what it has received even while its Python thread is busy, so the writers
#: need not hold more.
STREAM_DEPTH = 1000
#: Chunk compression of a recorded MCAP bag: the format's own (each chunk compressed, as
#: rosbag2's MCAP storage presets ``zstd_fast``/``zstd_small`` write it; metadata.yaml's
#: ``compression_mode`` stays ''), which rosbags, ``ros2 bag`` and Foxglove read.
COMPRESSIONS = ('none', 'zstd', 'lz4')
#: The recorder's: bags 2.9-3.4x smaller, no measurable CPU (docs/RECORDER.md, "Compression").
DEFAULT_COMPRESSION = 'zstd'


def bag_compression(storage: str, compression: str | None = None) -> str:
    """The chunk compression of a bag in ``storage`` (ValueError if it has none such):
    ``compression``, or None: :data:`DEFAULT_COMPRESSION` for mcap, 'none' for sqlite3 (no
    chunks)."""
    if compression is None:
        return DEFAULT_COMPRESSION if storage == 'mcap' else 'none'
    if compression not in COMPRESSIONS:
        raise ValueError(f'compression must be one of {list(COMPRESSIONS)}, got '
                         f'{compression!r}')
    if compression != 'none' and storage != 'mcap':
        raise ValueError(f'compression {compression!r} compresses MCAP chunks; storage '
                         f'{storage!r} has none (use compression none)')
    return compression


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


def resolved_topics(topics: Mapping[str, str] | None, namespace: str | None = '/'
                    ) -> tuple[dict[str, str], dict[str, str]]:
    """``(names, types)`` of ``topics`` (``{name: type}``, default :data:`TOPIC_TYPES`) in
    ``namespace``: each given name -> its resolved name, each resolved name -> its type."""
    given = dict(TOPIC_TYPES if topics is None else topics)
    names = {t: resolve(t, namespace) for t in given}
    return names, {names[t]: m for t, m in given.items()}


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
