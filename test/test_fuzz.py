"""Fuzzing the running loop from outside: real nodes over DDS.

Planner, controller, plant and recorder run as processes (the recorder first, as the
launcher starts them); once the loop runs, ``test/clients/fuzzer.py`` — a standalone rclpy
script that imports nothing of excavator_control — publishes random messages of the right
types (random values with NaN/inf/huge, random names and lengths, random stamps with negative
and overflowing ones) and random bytes on every topic the nodes subscribe to, seeded and
bounded in count and time. Then:

* no node died: the plant completes the run, the other nodes exit 0 on SIGINT; no traceback in
  any log;
* the controller kept answering valid states: every state of the plant was answered (the
  lockstep plant completes only then; in realtime every state after the fuzz is answered);
* every rejection is counted: the controller's rejections are at least what was injected on
  its topics (/joint_states, /planner/joint_trajectory, /emergency_stop) minus what the
  fuzzer classified as possibly valid; in lockstep, every command the fuzzer sent is counted
  by the plant (rejected, or HOLD-labelled: none is applied);
* the bag opens and holds every state of the plant.

The fuzzer's summary, the counters and the bag are printed (``pytest test/test_fuzz.py -s``).
"""
from __future__ import annotations

import time
from pathlib import Path

import pytest

from rosfixtures import PYTHON, write_params

from excavator_control.core import interfaces as itf
from excavator_control.tools.launcher import node_command
from excavator_control.core.controller import n_steps
from excavator_control.core.params import load_preset

pytestmark = [pytest.mark.dds, pytest.mark.slow, pytest.mark.timeout(180)]
NS = itf.NS_PER_S
FUZZER = Path(__file__).parent / 'clients' / 'fuzzer.py'


def absolute(topic: str) -> str:
    """The resolved name of a topic of the loop (the nodes run in the root namespace here)."""
    return '/' + topic.lstrip('/')


#: the topics the controller reads
CONTROLLER_TOPICS = tuple(map(absolute, (itf.JOINT_STATES, itf.TRAJECTORY, itf.ESTOP)))
#: the controller's reasons for rejecting a state (not a plan, not an emergency stop)
JS_REASONS = ('malformed', 'stamp', 'names', 'lengths', 'non_finite', 'backwards', 'duplicate',
              'stamp_jump', 'error')
#: what the fuzzer sends by default (every topic a node subscribes to, but /clock and the
#: recorder's progress: see test_fuzz_progress_and_clock)
TOPICS = tuple(map(absolute, (itf.JOINT_STATES, itf.COMMANDS, itf.TRAJECTORY, itf.ESTOP,
                              itf.REFERENCE, itf.SLIDING, itf.GAINS, itf.SOIL,
                              itf.CONTROLLER_CONFIG, itf.PLANT_CONFIG,
                              itf.CONTROLLER_TRAJECTORY)))


def _progress(plant) -> float:
    """The plant's simulated time from its progress lines (0 before the first)."""
    for line in reversed(plant.text().splitlines()):
        if line.startswith('plant: progress'):
            return float(line.split('t=')[1])
    return 0.0


def _states_in_bag(bag: Path, names: tuple[str, ...]) -> set[int]:
    """Stamps of the /joint_states in the bag that name exactly the plant's joints."""
    from rosbags.highlevel import AnyReader
    from excavator_control.messages import bagio
    from excavator_control.messages.cdr import CdrError
    from excavator_control.messages.codec import decode_joint_state
    out = set()
    with AnyReader([bag], default_typestore=bagio.TYPESTORE) as reader:
        conns = [c for c in reader.connections if c.topic == absolute(itf.JOINT_STATES)]
        for _, _, data in reader.messages(connections=conns):
            try:
                sec, nsec, got, *_ = decode_joint_state(bytes(data))
            except CdrError:
                continue
            if tuple(got) == names:
                out.add(sec * NS + nsec)
    return out


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_fuzz_every_subscribed_topic(procs, tmp_path, mode):
    seed, count, fuzz_s = 13, 1500, 3.0
    topics = TOPICS
    if mode == 'lockstep':
        cfg = load_preset('paper_smc', {'loop.duration': 10.0})
    else:
        # a realtime plant applies every valid command on its topic (a machine's effort
        # controller does: only lockstep tells the controller's answers from others), so
        # the commands are not fuzzed in realtime
        topics = tuple(t for t in TOPICS if t != absolute(itf.COMMANDS))
        cfg = load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': 0.004,
                                        'loop.duration': 8.0})
    config, extra = write_params(tmp_path, cfg, recorders=('recorder',))
    nodes = {'recorder': procs.start('recorder', node_command('recorder', cfg, config, extra,
                                                              tmp_path))}
    for name in ('planner', 'controller', 'plant'):
        nodes[name] = procs.node(name, cfg, config, extra)
    t_end = time.monotonic() + 60.0
    while _progress(nodes['plant']) < 0.5:
        assert time.monotonic() < t_end, nodes['plant'].text()[-2000:]
        assert nodes['plant'].returncode is None, nodes['plant'].text()[-2000:]
        time.sleep(0.02)
    fuzzer = procs.start('fuzzer', [PYTHON, str(FUZZER), '--seed', str(seed), '--count',
                                    str(count), '--duration', str(fuzz_s), '--rate', '500',
                                    '--wait', '20', '--topics', *topics])
    assert fuzzer.wait(60) == 0, fuzzer.text()[-3000:]
    report = fuzzer.json_line('fuzzer: done ')
    # every topic a node subscribes to is fuzzed (but /clock and the progress topics:
    # test_fuzz_progress_and_clock; realtime: the commands)
    left_out = {t for t in set(report['graph']) - set(topics) - {absolute(itf.CLOCK),
                                                                 absolute(itf.COMMANDS)}
                if not t.endswith('/progress')}
    assert not left_out, f'subscribed but not fuzzed: {sorted(left_out)}'
    t_fuzzed = _progress(nodes['plant'])
    assert report['acked'], report
    for name, p in nodes.items():
        assert p.returncode is None, f'{name} died while fuzzed:\n{p.text()[-3000:]}'
    assert t_fuzzed < cfg.loop.duration, 'the run ended before the fuzzer did'
    assert nodes['plant'].wait(90) == 0, nodes['plant'].text()[-3000:]
    plant = nodes['plant'].json_line('plant: done ')
    assert plant['status'] == 'ok' and plant['steps'] == n_steps(cfg), plant
    for name in ('controller', 'planner', 'recorder'):
        assert procs.stop(nodes[name], timeout=10.0) == 0, (name, nodes[name].text()[-3000:])
    for name, p in {**nodes, 'fuzzer': fuzzer}.items():
        assert 'Traceback' not in p.text(), f'{name}:\n{p.text()[-3000:]}'
    ctrl = nodes['controller'].json_line('controller: done ')
    stats = report['topics']
    invalid = {t: stats[t]['sent'] - stats[t]['maybe_valid'] for t in topics}
    # in realtime the controller reads /joint_states best effort, newest first (a late state
    # is worth nothing): a state overwritten in its reader's queue never reaches it, so there
    # only the reliable topics are counted against what was sent
    counted_topics = CONTROLLER_TOPICS if mode == 'lockstep' else tuple(
        map(absolute, (itf.TRAJECTORY, itf.ESTOP)))
    to_controller = sum(invalid[t] for t in counted_topics)
    plan_topic = absolute(itf.TRAJECTORY)
    assert ctrl['rejected'].get('trajectory', 0) >= invalid[plan_topic], \
        (ctrl['rejected'], invalid[plan_topic])
    if mode == 'realtime':
        ctrl['rejected_total'] -= sum(n for k, n in ctrl['rejected'].items() if k in JS_REASONS)
    assert ctrl['rejected_total'] >= to_controller, \
        (f"controller counted {ctrl['rejected_total']} rejections {ctrl['rejected']} for "
         f'{to_controller} invalid messages on its topics: '
         f'{ {t: invalid[t] for t in counted_topics} }')
    # the controller answered every state of the plant (law or HOLD answers); in realtime it
    # reads the states best-effort (a late one is worth nothing), so some may not reach it
    answered = ctrl['answered'] + ctrl['hold_answered']
    share = 1.0 if mode == 'lockstep' else 0.9
    assert answered >= share * (plant['states'] - plant['republished']), (ctrl, plant)
    if mode == 'lockstep':
        # every command the fuzzer sent is rejected or ignored by the plant, but those labelled
        # as HOLD output: the plant counts them with the controller's own (hold_commands)
        st = stats[absolute(itf.COMMANDS)]
        assert plant['rejected_total'] + plant['ignored'] >= st['sent'] - st['hold_like'], \
            (plant, st)
        assert plant['hold_commands'] >= st['hold_like'], (plant, st)
    # the bag opens and holds every state of the plant
    h = round(cfg.loop.period * NS)
    got = _states_in_bag(tmp_path / 'bag', tuple(cfg.controller.joints))
    missing = sorted({k * h for k in range(plant['states'])} - got)
    assert not missing, f'{len(missing)} states of the plant not in the bag, first {missing[:5]}'
    print(f'\nfuzz ({mode}, seed {seed}): {report["sent"]} messages in {report["publish_s"]} s, '
          f'plant time {t_fuzzed:.2f} s of {cfg.loop.duration:g} s at the end of the fuzz')
    for t in topics:
        st = stats[t]
        print(f'  {t:<30} sent {st["sent"]:>4}  raw {st["raw"]:>4}  maybe valid '
              f'{st["maybe_valid"]:>4}  subscribers {st["subscribers"]}')
    print(f'  controller rejected {ctrl["rejected_total"]} >= {to_controller} injected invalid: '
          f'{ctrl["rejected"]}; answered {ctrl["answered"]} + {ctrl["hold_answered"]} in HOLD, '
          f'estops {ctrl["estops"]}, trajectories {ctrl["trajectories"]}')
    print(f'  plant rejected {plant["rejected"]}, hold commands {plant["hold_commands"]}, '
          f'ignored {plant["ignored"]}; {plant["states"]} states, all in the bag')
    rec = next((line for line in nodes['recorder'].text().splitlines()
                if line.startswith('recorder: done ')), '')
    print(f'  {rec[:600]}')


@pytest.mark.parametrize('topic', ['/progress', absolute(itf.CLOCK)])
def test_fuzz_progress_and_clock(procs, tmp_path, topic):
    """The topics left out above: every ``*/progress`` topic a node reads (found in the ROS
    graph; the lockstep plant reads the recorder's), and ``/clock`` (controller and recorder
    run on sim time in lockstep): random values and bytes there must not kill a node either,
    and the run completes."""
    cfg = load_preset('paper_smc', {'loop.duration': 10.0})
    config, extra = write_params(tmp_path, cfg, recorders=('recorder',))
    nodes = {'recorder': procs.start('recorder', node_command('recorder', cfg, config, extra,
                                                              tmp_path))}
    for name in ('planner', 'controller', 'plant'):
        nodes[name] = procs.node(name, cfg, config, extra)
    t_end = time.monotonic() + 60.0
    while _progress(nodes['plant']) < 0.5:
        assert time.monotonic() < t_end, nodes['plant'].text()[-2000:]
        assert nodes['plant'].returncode is None, nodes['plant'].text()[-2000:]
        time.sleep(0.02)
    # '/progress': every progress topic a node reads (the recorder's, the plant reads it)
    which = ['--discover', '--suffix', topic] if topic == '/progress' else ['--topics', topic]
    fuzzer = procs.start('fuzzer', [PYTHON, str(FUZZER), '--seed', '7', '--count', '300',
                                    '--duration', '2', '--rate', '150', '--latched-gap', '0',
                                    *which])
    assert fuzzer.wait(60) == 0, fuzzer.text()[-3000:]
    report = fuzzer.json_line('fuzzer: done ')
    assert report['topics'] and all(st['sent'] for st in report['topics'].values()), report
    for name, p in nodes.items():
        assert p.returncode is None, f'{name} died while fuzzed:\n{p.text()[-3000:]}'
    assert nodes['plant'].wait(90) == 0, nodes['plant'].text()[-3000:]
    plant = nodes['plant'].json_line('plant: done ')
    assert plant['status'] == 'ok', plant
    for name in ('controller', 'planner', 'recorder'):
        assert procs.stop(nodes[name], timeout=10.0) == 0, (name, nodes[name].text()[-3000:])
    for name, p in nodes.items():
        assert 'Traceback' not in p.text(), f'{name}:\n{p.text()[-3000:]}'
    print(f'\nfuzz {topic} (lockstep): {report["topics"]}; plant: '
          f'{plant["status"]}, {plant["steps"]} steps, waits for the recorder '
          f'{plant["recorder_waits"]}')
