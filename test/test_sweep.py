"""``excavator sweep``: outputs, statistics and replayable worst cases (small N)."""
from __future__ import annotations

import dataclasses
import json
import math
import shlex

import numpy as np
import pytest

from excavator_control.tools import cli, sweep
from excavator_control.core.kinematics import tip
from excavator_control.sim.offline import simulate
from excavator_control.core.params import load_preset, parse_set


def test_wilson_matches_scipy() -> None:
    stats = pytest.importorskip('scipy.stats')
    for k, n in [(0, 10), (3, 10), (10, 10), (517, 1000), (1, 3)]:
        lo, hi = sweep.wilson(k, n)
        ref = stats.binomtest(k, n).proportion_ci(0.95, method='wilson')
        assert lo == pytest.approx(ref.low, abs=1e-12) and hi == pytest.approx(ref.high, abs=1e-12)


def test_scenarios_are_seeded_and_replayable() -> None:
    opts = dict(mass_range=0.3, soil_range=[0.5, 2.0], forms=['paper', 'jacobian'],
                periods=[0.001, 0.002], pose_offset=0.01, base_pose=(0.1, -0.6, -1.2),
                noise_q=1e-4, noise_qd=1e-3)
    seeds = [sweep.scenario_seed(0, i) for i in range(50)]
    assert len(set(seeds)) == 50 and seeds == [sweep.scenario_seed(0, i) for i in range(50)]
    a = [sweep.draw_scenario(s, opts) for s in seeds]
    assert a == [sweep.draw_scenario(s, opts) for s in seeds]
    for sc in a:
        assert all(0.7 <= x <= 1.3 for x in sc.mass_scale + sc.inertia_scale)
        assert 0.5 <= sc.soil_scale <= 2.0 and sc.period in (0.001, 0.002)
        assert max(abs(p - b) for p, b in zip(sc.initial_position, (0.1, -0.6, -1.2))) <= 0.01
        assert sc.noise_seed == sc.seed
    assert {sc.soil_form for sc in a} == {'paper', 'jacobian'}
    assert all(sc.actuator_delay is None and sc.told_delay is None for sc in a)


def test_actuators_are_drawn_after_the_other_draws_and_replayable() -> None:
    """Delay and lag per scenario from its seed, the controller told each x U(0.7, 1.3);
    the rest of the scenario is the one drawn without an actuator (paired comparisons)."""
    opts = dict(mass_range=0.3, soil_range=[0.5, 2.0], forms=['paper', 'jacobian'],
                periods=[0.002], pose_offset=0.01, base_pose=(0.1, -0.6, -1.2),
                noise_q=1e-4, noise_qd=1e-3)
    act = dict(opts, delays=[0.0, 0.1], lags=[0.02, 0.05], told_range=0.3)
    seeds = [sweep.scenario_seed(1, i) for i in range(200)]
    a = [sweep.draw_scenario(s, act) for s in seeds]
    assert a == [sweep.draw_scenario(s, act) for s in seeds]
    for sc, plain in zip(a, (sweep.draw_scenario(s, opts) for s in seeds)):
        assert 0.0 <= sc.actuator_delay <= 0.1 and 0.02 <= sc.actuator_lag <= 0.05
        assert 0.7 * sc.actuator_delay - 1e-5 <= sc.told_delay <= 1.3 * sc.actuator_delay + 1e-5
        assert 0.7 * sc.actuator_lag - 1e-5 <= sc.told_lag <= 1.3 * sc.actuator_lag + 1e-5
        assert dataclasses.replace(sc, actuator_delay=None, actuator_lag=None, told_delay=None,
                                   told_lag=None) == plain
        cfg = load_preset('improved_asmc', parse_set([x.split(' ', 1)[1]
                                                      for x in sc.set_args()]))
        assert (cfg.plant.actuator_delay, cfg.plant.actuator_lag, cfg.controller.actuator_delay,
                cfg.controller.actuator_lag) == (sc.actuator_delay, sc.actuator_lag,
                                                 sc.told_delay, sc.told_lag)
    told = np.array([sc.told_delay / sc.actuator_delay for sc in a if sc.actuator_delay > 0.01])
    assert told.min() < 0.8 and told.max() > 1.2
    bands = sweep.delay_bands(0.0, 0.1, 4)
    assert bands[0] == (0.0, 0.025) and bands[-1] == (0.075, 0.1)
    counts = [sum(sweep.in_band(sc.actuator_delay, b, j == 3) for sc in a)
              for j, b in enumerate(bands)]
    assert sum(counts) == 200 and min(counts) > 30
    assert sweep.in_band(0.1, bands[-1], True) and not sweep.in_band(0.025, bands[0], False)


@pytest.mark.slow
@pytest.mark.parametrize('actuator', ([], ['--delays', '0,0.1', '--lags', '0,0.1']),
                         ids=('ideal', 'actuator'))
def test_sweep_cli_small(tmp_path, capsys, actuator) -> None:
    out = tmp_path / 'sw'
    rc = cli.main(['sweep', '--n', '6', '--seed', '3', '--out', str(out), '--duration', '2.5',
                   '--periods', '0.002,0.005', '--workers', '2', '--worst', '2', '--quiet',
                   '--controllers', 'paper_smc,improved_asmc'] + actuator)
    assert rc == 0
    text = capsys.readouterr().out
    assert 'paper_smc' in text and 'improved_asmc' in text
    for f in ('sweep.md', 'sweep.json', 'tip_max_error.png', 'tip_rms_error.png',
              'chattering.png', 'success_by_period.png'):
        assert (out / f).stat().st_size > 0, f
    doc = json.loads((out / 'sweep.json').read_text())
    assert len(doc['scenarios']) == 6
    md = (out / 'sweep.md').read_text()
    assert '95 % CI' in md and 'excavator offline --preset improved_asmc' in md
    for c in ('paper_smc', 'improved_asmc'):
        s = doc['summary'][c]
        k = sum(sc['results'][c]['success'] for sc in doc['scenarios'])
        assert s['success'] == k and s['n'] == 6
        assert s['ci95'] == pytest.approx(list(sweep.wilson(k, 6)))
        bands = s['by_delay']
        assert len(bands) == (4 if actuator else 1)
        assert sum(b['n'] for b in bands) == 6 and sum(b['success'] for b in bands) == k
        for b in bands:
            scs = [sc for sc in doc['scenarios']
                   if b['delay_lo_s'] <= (sc['actuator_delay'] or 0.0) <= b['delay_hi_s']]
            assert b['n'] <= len(scs)
            assert b['ci95'] == (pytest.approx(list(sweep.wilson(b['success'], b['n'])))
                                 if b['n'] else None)
    assert ('Success rate by actuator delay' in md) == bool(actuator)
    if actuator:
        assert all(sc['actuator_delay'] is not None for sc in doc['scenarios'])
        for sc in doc['scenarios']:
            r = sc['results'][c]
            if r['success']:
                assert not r['diverged'] and r['tip_max_settled_cm'] < 5.0
    # every worst case replays as a single run, bit for bit: the command's configuration run
    # by excavator offline = the batch's run of that scenario, every logged term, and the
    # sweep's metrics are those of that run
    from excavator_control.sim import batch
    from excavator_plant.plant import measurement_noise
    for c in ('paper_smc', 'improved_asmc'):
        for w in doc['summary'][c]['worst']:
            argv = shlex.split(w['command'])
            assert argv[:4] == ['excavator', 'offline', '--preset', c]
            sets = [argv[i + 1] for i, a in enumerate(argv) if a == '--set']
            cfg = load_preset(c, parse_set(sets))
            assert cfg.plant.noise_seed == w['seed']
            assert cfg.plant.actuator_delay == (w['scenario']['actuator_delay'] or 0.0)
            assert cfg.controller.actuator_lag == (w['scenario']['told_lag'] or 0.0)
            log, _ = simulate(cfg)
            sc = batch.Scenario(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in w['scenario'].items()})
            res = batch.simulate_batch(load_preset(c, {'loop.duration': 2.5}), [sc],
                                       record=True)
            for name in batch.RECORDS:
                assert np.array_equal(res.records[name][0], getattr(log, name)), (c, name)
            assert res.tip_max_settled_cm[0] == w['tip_max_settled_cm']
            assert res.tip_rms_settled_cm[0] == w['tip_rms_settled_cm']
            # the max tip error of the true state, recomputed from the log (noise removed)
            nz = measurement_noise(cfg.plant, len(log.q))
            q_true = log.q - nz[0]
            te = np.array([math.hypot(*np.subtract(tip(cfg.machine, a), tip(cfg.machine, b)))
                           for a, b in zip(q_true, log.q_ref)]) * 100.0
            assert w['tip_max_settled_cm'] == pytest.approx(float(te[log.t >= 2.0].max()),
                                                            rel=1e-6)


def test_sweep_rejects_bad_arguments(tmp_path, capsys) -> None:
    rc = cli.main(['sweep', '--n', '2', '--out', str(tmp_path), '--forms', 'paper,bogus'])
    assert rc == 2
    assert 'bogus' in capsys.readouterr().err
    assert cli.main(['sweep', '--n', '2', '--out', str(tmp_path), '--delays', '0.1,0']) == 2
    assert '--delays' in capsys.readouterr().err
    # what the controller would be told (1.3 x 0.9 s) is beyond controller.actuator_lag's bound
    assert cli.main(['sweep', '--n', '2', '--out', str(tmp_path), '--lags', '0,0.9']) == 2
    assert 'actuator_lag' in capsys.readouterr().err


# -- on a Dask cluster ----------------------------------------------------------------------------
SMALL = ['--n', '8', '--seed', '5', '--duration', '1.2', '--periods', '0.002,0.005',
         '--chunk', '2', '--worst', '2', '--quiet', '--no-plots', '--controllers',
         'paper_smc,improved_asmc']


def _cluster():
    pytest.importorskip('distributed')
    from distributed import LocalCluster
    return LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host='127.0.0.1',
                        dashboard_address=None)


def _results(out) -> list:
    doc = json.loads((out / 'sweep.json').read_text())
    return [sc['results'] for sc in doc['scenarios']], doc['summary']


@pytest.mark.slow
def test_sweep_on_a_local_cluster_equals_the_local_sweep(tmp_path, capsys) -> None:
    """The same sweep locally and on 2 Dask worker processes (loopback): the same result,
    scenario by scenario, and the same summary (worst cases and their commands included)."""
    assert cli.main(['sweep', *SMALL, '--out', str(tmp_path / 'local')]) == 0
    with _cluster() as cluster:
        assert cli.main(['sweep', *SMALL, '--out', str(tmp_path / 'dask'), '--scheduler',
                         cluster.scheduler_address]) == 0
    assert 'Dask scheduler tcp://127.0.0.1' in capsys.readouterr().out
    local, s_local = _results(tmp_path / 'local')
    dask, s_dask = _results(tmp_path / 'dask')
    assert local == dask
    assert s_local == s_dask


@pytest.mark.slow
def test_a_worker_lost_mid_sweep_costs_only_its_chunks() -> None:
    """One of two workers is killed (SIGKILL) after the first chunk came back: the sweep
    completes on the other (and on the one its nanny restarts) with the same result."""
    import os
    import signal

    from excavator_control.sim import batch
    cfg = load_preset('paper_asmc', {'loop.duration': 1.0})
    opts = dict(mass_range=0.3, soil_range=[0.5, 2.0], forms=['paper', 'jacobian'],
                periods=[0.002], pose_offset=0.01, base_pose=(0.1, -0.6, -1.2),
                noise_q=1e-4, noise_qd=1e-3)
    scs = [sweep.draw_scenario(sweep.scenario_seed(1, i), opts) for i in range(24)]
    jobs = [(cfg, scs[i:i + 2], None) for i in range(0, len(scs), 2)]
    local = batch.run_jobs(jobs)
    with _cluster() as cluster:
        pids = [w.process.process.pid for w in cluster.workers.values()]
        done = []

        def progress(k: int) -> None:
            done.append(k)
            if len(done) == 1:
                os.kill(pids[0], signal.SIGKILL)

        remote = batch.run_jobs(jobs, scheduler=cluster.scheduler_address, progress=progress)
        with pytest.raises(ProcessLookupError):
            os.kill(pids[0], 0)
    assert len(done) == len(jobs)
    for a, b in zip(local, remote):
        for name in ('diverged', 'tip_max_cm', 'tip_max_settled_cm', 'tip_rms_settled_cm',
                     'joint_rms_settled', 'torque_tv_rate', 'torque_peak', 'ks_final'):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


def test_progress_without_a_terminal_prints_lines(capsys) -> None:
    import io
    buf = io.StringIO()
    with sweep.Progress(100, 'sweep 1x1', every=0.0, stream=buf) as bar:
        bar.update(40)
        bar.update(60)
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith('sweep 1x1: 40/100 scenario-steps (40 %)')
    assert lines[-1].startswith('sweep 1x1: 100/100 scenario-steps (100 %)')
    quiet = io.StringIO()
    with sweep.Progress(10, 'x', quiet=True, every=0.0, stream=quiet) as bar:
        bar.update(10)
    assert quiet.getvalue() == ''
