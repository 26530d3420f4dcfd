"""``excavator sweep``: outputs, statistics and replayable worst cases (small N)."""
from __future__ import annotations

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


@pytest.mark.slow
def test_sweep_cli_small(tmp_path, capsys) -> None:
    out = tmp_path / 'sw'
    rc = cli.main(['sweep', '--n', '6', '--seed', '3', '--out', str(out), '--duration', '2.5',
                   '--periods', '0.002,0.005', '--workers', '2', '--worst', '2', '--quiet',
                   '--controllers', 'paper_smc,improved_asmc'])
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
