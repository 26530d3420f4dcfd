"""Read a recorded run (offline or DDS bag, any recorder) into arrays: :func:`load_run` ->
:class:`Run`, aligned by ``header.stamp`` (and each answer's label), never by log time.
Which loop, configuration, pairing and time base: docs/ANALYSIS.md."""
from __future__ import annotations

import re
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from ..core import interfaces as itf
from ..core.params import ParameterError, RunConfig, overrides_from_ros_yaml, yaml_load
from ..messages import codec, rosmsg
from . import streams as st
from .streams import REQUIRED, WANTED, BagError, Topic

#: :attr:`Run.config_source` when the bag holds no configuration and none was given
NO_CONFIG = ''


@dataclass
class Trajectory:
    """The planner's JointTrajectory: times [s] and per-joint positions/velocities."""

    t: np.ndarray                  # (m,) absolute time of each point: stamp + time_from_start
    positions: np.ndarray          # (m, 3)
    velocities: np.ndarray | None  # (m, 3)
    start_ns: int                  # the plan's start: header.stamp + the first point's time
    plan: Any = None               # core.trajectory.JointTrajectoryData: the controller's plan


@dataclass
class Run:
    """One run's arrays, one row per state (same names and meaning as ``offline.RunLog``);
    an optional array is None when its topic was not recorded, NaN in a row without a
    matching message. ``config_source``, ``plant_source`` ('': the dataclass default):
    docs/ANALYSIS.md; :data:`NO_CONFIG`: none, ``cfg`` then holds only the joints and the
    period seen in the bag (:attr:`has_config`)."""

    path: Path
    cfg: RunConfig
    config_text: str
    joints: tuple[str, ...]
    t_ns: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray | None
    tau: np.ndarray | None
    q_ref: np.ndarray
    qd_ref: np.ndarray
    qdd_ref: np.ndarray
    s: np.ndarray | None
    integral: np.ndarray | None
    switching: np.ndarray | None
    ks: np.ndarray | None
    tau_m: np.ndarray | None
    soil: np.ndarray | None
    trajectory: Trajectory | None = None
    tau_alignment: str = ''        # 'answer', 'index', 'log_time' or '' (no commands)
    # the distinct stamps (sorted) of joint_states and of controller/reference
    recorded_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    answered_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    hold_outputs: int = 0          # HOLD outputs on the command topic
    trajectories: int = 0          # messages on trajectory_topic (where the plan came from)
    label: str = ''
    notes: list[str] = field(default_factory=list)
    cache: dict[str, Any] = field(default_factory=dict, repr=False)
    config_source: str = NO_CONFIG
    plant_source: str = ''
    namespace: str = '/'           # the loop's
    trajectory_topic: str = ''
    configs: int = 0               # messages on the configuration topic used

    @property
    def has_config(self) -> bool:
        """True if the run's configuration is known (recorded or given)."""
        return self.config_source != NO_CONFIG

    def topic(self, name: str) -> str:
        """The resolved name of relative ``name`` in the run's namespace."""
        return itf.resolve(name, self.namespace)

    @property
    def t(self) -> np.ndarray:
        """State times in s (the same conversion as ``interfaces.stamp_seconds``)."""
        return self.t_ns / itf.NS_PER_S

    def __len__(self) -> int:
        return len(self.t_ns)


# -- bag access --------------------------------------------------------------------------
def resolve_bag(path: Path | str) -> Path:
    """A bag directory, a storage file, or a run directory holding ``bag/``."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f'{p}: no such bag')
    if p.is_dir() and not (p / 'metadata.yaml').exists():
        if (p / 'bag' / 'metadata.yaml').exists():
            return p / 'bag'
        raise BagError(f'{p}: not a rosbag2 bag (no metadata.yaml); if it is a killed '
                       f'recording, run `excavator bag recover {p}` first')
    return p


def select_namespace(path: Path, topics: dict[str, Topic], namespace: str | None = None,
                     every: Sequence[str] = ()) -> tuple[str, dict[str, Topic]]:
    """The loop's namespace and its topics by relative name (see the module docstring);
    ``namespace`` None: the one namespace that holds a loop. BagError naming what is there
    when there is none, or several."""
    per: dict[str, dict[str, Topic]] = {}
    for name, tp in topics.items():
        hit = itf.split_namespace(name, WANTED)
        if hit is not None:
            per.setdefault(hit[0], {})[hit[1]] = tp
    loops = sorted(ns for ns, t in per.items() if all(r in t for r in REQUIRED))
    if namespace is not None:
        ns = itf.normalize_namespace(namespace)
    elif len(loops) == 1:
        ns = loops[0]
    elif loops:
        raise BagError(f'{path}: the bag holds {len(loops)} loops, in {loops}; choose one '
                       '(--namespace NS)')
    else:       # name what is missing where the most of a loop is
        ns = max(per, key=lambda n: (sum(r in per[n] for r in REQUIRED), n == '/'),
                 default='/')
    chosen = dict(per.get(ns, {}))
    for topic in REQUIRED:
        if topic not in chosen:
            where = f' (loops in the bag: {loops})' if loops else ''
            raise BagError(f'{path}: topic {itf.resolve(topic, ns)} is missing or empty; the '
                           f'analysis needs {[itf.resolve(t, ns) for t in REQUIRED]}{where}; '
                           f'the bag has {sorted(every or topics)}')
    legacy = per.get('/', {}).get(itf.RUN_CONFIG)
    if itf.RUN_CONFIG not in chosen and legacy is not None:
        chosen[itf.RUN_CONFIG] = legacy           # older recorders wrote /run/config
    return ns, chosen


class BagScan:
    """A bag read storage file by storage file as a recording grows: :meth:`poll` reads the
    splits ``metadata.yaml`` lists (the recorder lists a split once it is closed,
    :mod:`..messages.bagtools`) not read yet, :meth:`load` the rest, giving what
    :func:`load_run` gives. MCAP chunk compression is read; rosbag2's file/message one not."""

    def __init__(self, bag: Path | str, label: str = '', namespace: str | None = None,
                 config: Any = None) -> None:
        self.path = Path(bag)
        self.label = label
        self.namespace = namespace
        self.config = config
        self.messages = 0
        self._done: set[str] = set()
        self._acc: dict[str, st.Acc] = {}

    def _listed(self) -> list[str]:
        try:
            text = (self.path / 'metadata.yaml').read_text()
        except FileNotFoundError:
            return []             # nothing closed yet
        try:
            info = yaml_load(text)['rosbag2_bagfile_information']
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise BagError(f'{self.path}/metadata.yaml: not rosbag2 metadata: {exc}') from exc
        if info.get('compression_mode'):
            raise BagError(f'{self.path}: compressed ({info["compression_mode"]}); read it '
                           'with load_run')
        return [str(f) for f in info.get('relative_file_paths') or []]

    def poll(self) -> int:
        """Read the listed storage files not read yet; returns how many messages they had."""
        n = 0
        for name in self._listed():
            if name not in self._done:
                n += self._read_file(self.path / name)
                self._done.add(name)
        self.messages += n
        return n

    def _read_file(self, path: Path) -> int:
        from ..messages.bagtools import open_storage
        try:
            reader = open_storage(path)
        except Exception as exc:  # noqa: BLE001 - rosbags raises several unrelated types
            raise BagError(f'{path}: cannot open storage file: {exc}') from exc
        with closing(reader):
            return st.take(reader, self._acc)

    def load(self) -> Run:
        """Read what is left and align it into a :class:`Run` (like :func:`load_run`)."""
        self.poll()
        topics = st.sorted_topics(self._acc)
        ns, chosen = select_namespace(self.path, topics, self.namespace)
        return _run_from_topics(self.path, chosen, self.label, ns, self.config)


def _preset(text: str) -> str:
    """The preset named in the first line of a run file (``RunConfig.to_ros_yaml``)."""
    m = re.search(r'preset:\s*([^\s)]+)', text.splitlines()[0] if text else '')
    return m.group(1) if m and m.group(1) != '-' else ''


def parse_config(text: str, where: str = 'run/config') -> RunConfig:
    """The RunConfig of one parameter file text (a run file, ``controller/config``)."""
    try:
        doc = yaml_load(text) or {}
        return RunConfig(preset=_preset(text)).with_overrides(overrides_from_ros_yaml(doc))
    except (yaml.YAMLError, ParameterError) as exc:
        raise BagError(f'{where}: invalid run configuration: {exc}') from exc


def _text(topics: dict[str, Topic], topic: str, k: int = 0) -> str:
    tp = topics[topic]
    return str(st.decode(topic, rosmsg.deserialize, tp.raw[k], tp.msgtype).data)


def run_config(path: Path, topics: dict[str, Topic], ns: str,
               config: Any = None) -> tuple[RunConfig | None, str, str, str, int, list[str]]:
    """``(cfg, config_source, plant_source, text, messages, notes)`` of a run (the order:
    docs/ANALYSIS.md); cfg None when there is none. ``config``: a :class:`RunConfig` or the
    path of a parameter file."""
    from ..messages.config_topics import config_from_texts
    notes: list[str] = []
    recorded = [t for t in (itf.CONTROLLER_CONFIG, itf.RUN_CONFIG) if t in topics]
    if config is not None:
        if isinstance(config, RunConfig):
            cfg, src, text, given = config, 'given', config.to_ros_yaml(), ('plant',)
        else:
            src = f'file {config}'
            text = Path(config).read_text()
            try:
                cfg, given = config_from_texts({src: text}, preset=_preset(text))
            except ParameterError as exc:
                raise BagError(str(exc)) from exc
        if recorded:
            notes.append(f'configuration from {src}: the recorded '
                         f'{itf.resolve(recorded[0], ns)} is not used')
        return cfg, src, src if 'plant' in given else '', text, 1, notes
    if itf.CONTROLLER_CONFIG in topics:
        texts = {itf.resolve(itf.CONTROLLER_CONFIG, ns):
                 _text(topics, itf.CONTROLLER_CONFIG)}
        if itf.PLANT_CONFIG in topics:
            texts[itf.resolve(itf.PLANT_CONFIG, ns)] = _text(topics, itf.PLANT_CONFIG)
        try:
            cfg, given = config_from_texts(texts)
        except ParameterError as exc:
            raise BagError(f'{path}: {exc}') from exc
        n = len(topics[itf.CONTROLLER_CONFIG].raw)
        if n > 1:
            notes.append(f'{n} messages on {itf.resolve(itf.CONTROLLER_CONFIG, ns)} (parameters '
                         'changed during the run): the first is used')
        plant = itf.resolve(itf.PLANT_CONFIG, ns) if 'plant' in given else ''
        return cfg, itf.resolve(itf.CONTROLLER_CONFIG, ns), plant, '\n'.join(texts.values()), \
            n, notes
    if itf.RUN_CONFIG in topics:
        text = _text(topics, itf.RUN_CONFIG)
        name = f'{itf.RUN_CONFIG} (an older recorder\'s)'
        cfg = parse_config(text, f'{path}: {itf.RUN_CONFIG}')
        return cfg, name, name, text, len(topics[itf.RUN_CONFIG].raw), notes
    return None, NO_CONFIG, '', '', 0, notes


def _at(stamps: np.ndarray, values: np.ndarray,
        common: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``values`` (the first of each stamp) at the sorted stamps ``common``, NaN
    where a stamp has none, and the mask of the stamps that have one."""
    _, u = np.unique(stamps, return_index=True)
    if not len(u):
        return (np.full((len(common),) + values.shape[1:], np.nan),
                np.zeros(len(common), dtype=bool))
    su = stamps[u]
    pos = np.minimum(np.searchsorted(su, common), len(u) - 1)
    hit = su[pos] == common
    rows = u[pos[hit]]
    if len(rows) == len(common):          # a row at every stamp: no NaN to fill
        same = len(rows) == len(values) and bool(np.all(rows == np.arange(len(rows))))
        return (values if same else values[rows]), hit
    out = np.full((len(common),) + values.shape[1:], np.nan)
    out[hit] = values[rows]
    return out, hit


def load_run(bag: Path | str, label: str = '', config: Any = None,
             namespace: str | None = None) -> Run:
    """Read a bag into a :class:`Run` (see the module docstring): the loop in ``namespace``
    (None: the one loop of the bag), with the configuration ``config`` (a RunConfig or a
    parameter file's path; None: the recorded one, if any)."""
    path = resolve_bag(bag)
    topics, every = st.read_topics(path)
    ns, chosen = select_namespace(path, topics, namespace, every)
    return _run_from_topics(path, chosen, label, ns, config)


def _reference_names(topics: dict[str, Topic]) -> tuple[str, ...]:
    """The joints of a bag without configuration: the names on controller/reference."""
    tp = topics[itf.REFERENCE]
    first = tp.blocks[0] if tp.blocks else tp.raw
    names = tuple(first[0] if isinstance(first, tuple) else
                  st.decode(itf.REFERENCE, codec.decode_joint_state, first[0])[2])
    if not names or len(set(names)) != len(names):
        raise BagError(f'topic {itf.REFERENCE}: joint names {list(names)} cannot name the '
                       'joints (no configuration recorded or given)')
    return names


def _inferred_config(state_t_ns: np.ndarray, joints: tuple[str, ...]) -> RunConfig:
    """What a bag without configuration tells of one: the joints, ``loop.period`` (the
    median step of the states) and ``loop.duration`` (their span); the rest is unknown."""
    from ..core.params import ControllerParams, LoopParams
    t = np.unique(state_t_ns)
    step = float(np.median(np.diff(t))) / itf.NS_PER_S if len(t) > 1 else 0.001
    step = min(max(step, 1e-5), 1.0)
    span = max(float(t[-1] - t[0]) / itf.NS_PER_S, step) if len(t) else step
    if len(joints) != 3:
        raise BagError(f'topic {itf.REFERENCE}: {len(joints)} joints {list(joints)}; the '
                       'analysis needs three (boom, stick, bucket)')
    return RunConfig(loop=LoopParams(period=step, duration=span),
                     controller=ControllerParams().replace(joints=joints))


def _run_from_topics(path: Path, topics: dict[str, Topic], label: str,
                     ns: str = '/', config: Any = None) -> Run:
    cfg, source, plant_source, text, n_cfg, notes = run_config(path, topics, ns, config)
    if cfg is None:
        joints = _reference_names(topics)
        notes.append('no configuration in the bag (no controller/config, no run/config) and '
                     'none given (--config FILE): the metrics that need the model are skipped')
    else:
        joints = tuple(cfg.controller.joints)
        if not plant_source:
            notes.append(f'no plant section ({itf.resolve(itf.PLANT_CONFIG, ns)} not recorded: a '
                         'machine\'s bridge publishes none): the plant is taken to be the '
                         'configured machine (plant defaults)')

    def R(topic: str) -> str:
        return itf.resolve(topic, ns)

    def js(topic: str) -> st.JointStates | None:
        return st.joint_states(R(topic), topics[topic], joints) if topic in topics else None

    state, ref, sl, gn = js(itf.JOINT_STATES), js(itf.REFERENCE), js(itf.SLIDING), js(itf.GAINS)
    assert state is not None and ref is not None
    for topic, src, k in ((itf.JOINT_STATES, state, 0), (itf.JOINT_STATES, state, 1),
                          (itf.REFERENCE, ref, 0), (itf.REFERENCE, ref, 1),
                          (itf.REFERENCE, ref, 2)):
        if src.arrays[k] is None:
            what = ('position', 'velocity', 'effort')[k]
            raise BagError(f'{path}: topic {R(topic)} carries no {what} per joint')
    # states: stamps common to every stamped state topic
    common = np.unique(state.t_ns)
    for other in (ref, sl, gn):
        if other is not None:
            common = np.intersect1d(common, other.t_ns, assume_unique=False)
    if len(common) == 0:
        raise BagError(f'{path}: no stamp is common to {R(itf.JOINT_STATES)} and the '
                       'controller topics; nothing to align')
    dropped = len(np.unique(state.t_ns)) - len(common)
    if dropped:
        notes.append(f'{dropped} state(s) without a matching controller message were dropped')

    def pick(src: st.JointStates | None, k: int) -> np.ndarray | None:
        if src is None or src.arrays[k] is None:
            return None
        return _at(src.t_ns, src.arrays[k], common)[0]     # every common stamp is there

    if cfg is None:
        cfg = _inferred_config(common, joints)
    tau, alignment, holds = None, '', 0
    if itf.COMMANDS in topics:
        tp = topics[itf.COMMANDS]
        keep = [i for i, b in enumerate(tp.raw) if not codec.is_hold_output(b)]
        holds = len(tp.raw) - len(keep)
        if holds:                         # HOLD output answers no state: not a command to pair
            notes.append(f'{holds} HOLD outputs on {R(itf.COMMANDS)} skipped')
            tp = Topic(tp.msgtype, [tp.raw[i] for i in keep], tp.log_ns[keep])
        ref_sorted = np.sort(ref.t_ns, kind='stable')
        cmd, answered = (st.decode(R(itf.COMMANDS), codec.decode_answers, tp.raw, len(joints))
                         if tp.raw else (np.zeros((0, len(joints))), np.zeros(0, dtype=np.int64)))
        labelled = answered >= 0
        if labelled.any():                # answers: each names the state it answers
            if not labelled.all():
                notes.append(f'{int((~labelled).sum())} command(s) on {R(itf.COMMANDS)} '
                             'without an answer label (not the controller\'s answers) skipped')
            cmd, cmd_t = cmd[labelled], answered[labelled]
            alignment = 'answer'
        elif len(cmd) == len(ref.t_ns):
            cmd_t = ref_sorted
            alignment = 'index'
        else:
            k = np.searchsorted(ref_sorted, tp.log_ns, side='right') - 1
            ok = k >= 0
            cmd, cmd_t = cmd[ok], ref_sorted[k[ok]]
            alignment = 'log_time'
            notes.append(f'{len(tp.raw)} commands for {len(ref.t_ns)} '
                         'references: commands aligned by log time')
        tau, hit = _at(cmd_t, cmd, common)
        if not hit.all():
            notes.append(f'{int((~hit).sum())} state(s) have no command (NaN)')
        repeated = int(labelled.sum()) - len(np.unique(cmd_t))
        if alignment == 'answer' and repeated > 0:
            notes.append(f'{repeated} answer(s) to a state answered before '
                         '(a restarted plant): the first is used')
    soil = None                           # the plant's soil force (F, Ft, Fn) at each state
    if itf.SOIL in topics:
        soil, hit = _at(*st.vector3s(R(itf.SOIL), topics[itf.SOIL]), common)
        bad = hit & ~np.all(np.isfinite(soil), axis=1)
        if bad.any():                     # validated before use: a non-finite force is unknown
            soil[bad] = np.nan
            notes.append(f'{int(bad.sum())} {R(itf.SOIL)} message(s) with non-finite values '
                         'not used (NaN)')
        if not hit.all():
            notes.append(f'{int((~hit).sum())} state(s) have no {R(itf.SOIL)} message (NaN)')
    traj, n_traj, traj_topic = _plan(topics, joints, R, notes)
    return Run(path=path, cfg=cfg, config_text=text, joints=joints, t_ns=common,
               q=pick(state, 0), qd=pick(state, 1), effort=pick(state, 2), tau=tau,
               q_ref=pick(ref, 0), qd_ref=pick(ref, 1), qdd_ref=pick(ref, 2),
               s=pick(sl, 0), integral=pick(sl, 1), switching=pick(sl, 2),
               ks=pick(gn, 0), tau_m=pick(gn, 2), soil=soil, trajectory=traj,
               tau_alignment=alignment, recorded_t_ns=np.unique(state.t_ns),
               answered_t_ns=np.unique(ref.t_ns), hold_outputs=holds, trajectories=n_traj,
               label=label or default_label(path, cfg), notes=notes, config_source=source,
               plant_source=plant_source, namespace=ns,
               trajectory_topic=R(traj_topic) if traj_topic else '', configs=n_cfg)


def _plan(topics: dict[str, Topic], joints: Sequence[str], R: Any,
          notes: list[str]) -> tuple[Trajectory | None, int, str]:
    """The plan of the time base: the first usable message of the plan in effect
    (controller/joint_trajectory: the plan as the controller placed it), else the last of
    planner/joint_trajectory; ``(plan, messages on its topic, topic)``."""
    why = (f'joints {list(joints)} missing, no points, a non-finite value or an invalid '
           'stamp')
    if itf.CONTROLLER_TRAJECTORY in topics:
        tr = topics[itf.CONTROLLER_TRAJECTORY]
        for k, raw in enumerate(tr.raw):
            traj = _trajectory(st.decode(R(itf.CONTROLLER_TRAJECTORY), rosmsg.deserialize,
                                         raw, tr.msgtype), joints)
            if traj is not None:
                try:                           # what its sampler reads (core.trajectory)
                    traj.plan = codec.decode_trajectory(raw)
                except ValueError:             # (a plan without accelerations: not ours)
                    pass
                if k:
                    notes.append(f'{R(itf.CONTROLLER_TRAJECTORY)}: the first {k} message(s) '
                                 'not usable; the plan is the next one')
                if len(tr.raw) > 1:
                    notes.append(f'{len(tr.raw)} plans in effect on '
                                 f'{R(itf.CONTROLLER_TRAJECTORY)} (replacements): the run\'s '
                                 'time base is the first')
                return traj, len(tr.raw), itf.CONTROLLER_TRAJECTORY
        notes.append(f'{R(itf.CONTROLLER_TRAJECTORY)}: no usable message ({why}); the plan is '
                     f'taken from {R(itf.TRAJECTORY)}')
    if itf.TRAJECTORY in topics:
        tr = topics[itf.TRAJECTORY]
        traj = _trajectory(st.decode(R(itf.TRAJECTORY), rosmsg.deserialize, tr.raw[-1],
                                     tr.msgtype), joints)
        if traj is None:
            notes.append(f'{R(itf.TRAJECTORY)}: the last message is not usable ({why}); the '
                         'plan is taken from the configuration')
            return None, len(tr.raw), ''
        if len(tr.raw) > 1:
            notes.append(f'{len(tr.raw)} messages on {R(itf.TRAJECTORY)}: the last one is the '
                         'plan')
        return traj, len(tr.raw), itf.TRAJECTORY
    return None, 0, ''


def _trajectory(msg: Any, joints: Sequence[str]) -> Trajectory | None:
    """The plan of a JointTrajectory, or None if it cannot be used (checked before use):
    our joints missing, no points, positions of the wrong length or non-finite, an
    invalid stamp (nanosec outside [0, 1e9)) or point times that go backwards."""
    names = list(msg.joint_names)
    stamps = [msg.header.stamp] + [p.time_from_start for p in msg.points]
    if (any(j not in names for j in joints) or not len(msg.points)
            or any(not 0 <= s.nanosec < itf.NS_PER_S for s in stamps)
            or any(len(p.positions) != len(names) for p in msg.points)):
        return None
    idx = [names.index(j) for j in joints]
    t0 = msg.header.stamp.sec * itf.NS_PER_S + msg.header.stamp.nanosec
    t_ns = np.array([t0 + p.time_from_start.sec * itf.NS_PER_S + p.time_from_start.nanosec
                     for p in msg.points], dtype=np.int64)
    if np.any(np.diff(t_ns) < 0):
        return None
    pos = np.array([np.asarray(p.positions, dtype=float)[idx] for p in msg.points])
    vel = None
    if all(len(p.velocities) == len(names) for p in msg.points):
        vel = np.array([np.asarray(p.velocities, dtype=float)[idx] for p in msg.points])
    if not np.all(np.isfinite(pos)) or (vel is not None and not np.all(np.isfinite(vel))):
        return None
    return Trajectory(t_ns / itf.NS_PER_S, pos, vel, int(t_ns[0]))


def default_label(path: Path, cfg: RunConfig) -> str:
    """The preset name, else the bag's directory name."""
    return cfg.preset or (path.parent.name if path.name == 'bag' else path.name)
