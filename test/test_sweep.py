"""``excavator sweep``: outputs, statistics and replayable worst cases (small N)."""
from __future__ import annotations

import json
import math
import shlex

import numpy as np
import pytest

from excavator_control import cli, sweep
from excavator_control.kinematics import tip
from excavator_control.offline import simulate
from excavator_control.params import load_preset, parse_set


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
    # the worst case replays as a single run with the same max tip error (true state)
    w = doc['summary']['improved_asmc']['worst'][0]
    argv = shlex.split(w['command'])
    assert argv[:4] == ['excavator', 'offline', '--preset', 'improved_asmc']
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == '--set']
    cfg = load_preset('improved_asmc', parse_set(sets))
    assert cfg.plant.noise_seed == w['seed']
    log, _ = simulate(cfg)
    from excavator_control.loop import measurement_noise
    nz = measurement_noise(cfg.plant, len(log.q))
    q_true = log.q - nz[0]
    te = np.array([math.hypot(*np.subtract(tip(cfg.machine, a), tip(cfg.machine, b)))
                   for a, b in zip(q_true, log.q_ref)]) * 100.0
    assert w['tip_max_settled_cm'] == pytest.approx(float(te[log.t >= 2.0].max()), rel=1e-6)


def test_sweep_rejects_bad_arguments(tmp_path, capsys) -> None:
    rc = cli.main(['sweep', '--n', '2', '--out', str(tmp_path), '--forms', 'paper,bogus'])
    assert rc == 2
    assert 'bogus' in capsys.readouterr().err
