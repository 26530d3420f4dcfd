"""``excavator targets``: the table's rows, offline and over DDS."""
from __future__ import annotations

import pytest

import rosfixtures  # noqa: F401  (environment: LOCALHOST, the run's ROS_DOMAIN_ID)

from excavator_control.tools.targets import evaluate, noise_levels


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(240)
def test_noisy_targets_over_dds_equal_the_offline_ones(tmp_path) -> None:
    """With sensor noise the lockstep DDS runs (the plant node adds plant.noise_*) give the
    offline runs' rows exactly: the same states, commands and metrics."""
    noise = ((5e-4, 5e-3),)
    extra = {'loop.duration': 1.0, 'plant.noise_seed': 3}
    rows = {mode: evaluate((0.002,), tmp_path / mode, mode, extra, show=lambda *a: None,
                           noise=noise) for mode in ('offline', 'lockstep')}
    assert len(rows['offline']) == 3 and rows['offline'][0]['noise_q'] == 5e-4
    assert rows['lockstep'] == rows['offline']


@pytest.mark.parametrize('q, qd, match', [
    ('1e-4,5e-4', '1e-3', 'has 2 levels but --noise-qd 1'),
    ('-1e-4', '1e-3', 'finite and >= 0'),
    ('nan', '1e-3', 'finite and >= 0'),
])
def test_noise_levels_are_checked(q: str, qd: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        noise_levels(q, qd)


def test_delay_margin_is_the_last_bounded_delay_before_the_first_unbounded_one() -> None:
    """paper_asmc at 10 ms on a 50 ms lag: 0 and 10 ms of delay keep every joint below
    1 rad/s, 20 ms does not; the scan stops there and reports 10 ms with its metrics."""
    from excavator_control.tools.targets import bounded_at, delay_margin
    r = delay_margin('paper_asmc', 0.01, 0.05)
    assert (r['delay'], r['first_unbounded'], r['runs']) == (0.01, 0.02, 3)
    assert r['metrics']['bounded'] and r['metrics']['rate_max'] <= 1.0
    assert not bounded_at('paper_asmc', 0.01, 0.05, 0.02)['bounded']
    assert r['metrics'] == bounded_at('paper_asmc', 0.01, 0.05, 0.01)


def test_noisy_sensors_improved_asmc_torque_varies_a_tenth_of_paper_smcs_and_tracks_better():
    """The noisy TV target on the example bridge's noise (5e-4 rad, 5e-3 rad/s) at 2 ms,
    soil off, 1–6 s: improved_asmc's command total variation ≤ 10 % of paper_smc's on every
    joint and its RMS error ≤ paper_smc's × 1.1 (deterministic: the offline run, the noise
    from its seed)."""
    import numpy as np

    from excavator_control.core.params import load_preset
    from excavator_control.sim.offline import simulate
    res = {}
    for preset in ('paper_smc', 'improved_asmc'):
        log, _ = simulate(load_preset(preset, {
            'loop.period': 0.002, 'soil.form': 'none', 'loop.duration': 6.0,
            'plant.noise_q': 5e-4, 'plant.noise_qd': 5e-3, 'plant.noise_seed': 7}))
        m = (log.t_ns >= 1_000_000_000) & (log.t_ns <= 6_000_000_000)
        res[preset] = (np.sum(np.abs(np.diff(log.tau[m], axis=0)), axis=0),
                       np.sqrt(np.mean((log.q_ref[m] - log.q[m]) ** 2, axis=0)))
    (tv_smc, rms_smc), (tv_imp, rms_imp) = res['paper_smc'], res['improved_asmc']
    assert np.all(tv_imp <= 0.1 * tv_smc), res
    assert np.all(rms_imp <= 1.1 * rms_smc), res


def test_targets_run_on_each_machine_of_lags_and_delays(tmp_path, capsys) -> None:
    """--lags x --delays: the table on each machine, the controller told its actuator; the
    ideal machine's rows are those of the run without an actuator."""
    import json
    from excavator_control.tools import cli
    from excavator_control.tools.targets import evaluate
    out = tmp_path / 'act'
    rc = cli.main(['targets', '--mode', 'offline', '--periods', '0.01', '--lags', '0,0.05',
                   '--delays', '0,0.02', '--set', 'loop.duration=1.0', '--out', str(out)])
    assert rc == 0
    rows = json.loads((out / 'targets.json').read_text())
    machines = list(dict.fromkeys((r['lag'], r['delay']) for r in rows))
    assert machines == [(0.0, 0.0), (0.0, 0.02), (0.05, 0.0), (0.05, 0.02)]
    md = (out / 'targets.md').read_text()
    assert md.count('## Actuator lag') == 4 and '--lags 0,0.05 --delays 0,0.02' in md
    ideal = evaluate((0.01,), tmp_path / 'ideal', 'offline', {'loop.duration': 1.0},
                     show=lambda *a: None)
    assert [{k: v for k, v in r.items() if k not in ('lag', 'delay')}
            for r in rows if (r['lag'], r['delay']) == (0.0, 0.0)] == json.loads(
                json.dumps(ideal))
    by = {m: [r['rms_imp'] for r in rows if (r['lag'], r['delay']) == m] for m in machines}
    assert len(set(map(tuple, by.values()))) == 4
    from excavator_control.analysis import load_run
    cfg = load_run(out / 'lag50ms-delay20ms' / 'improved_asmc-10ms' / 'bag').cfg
    assert (cfg.plant.actuator_lag, cfg.plant.actuator_delay) == (0.05, 0.02)
    assert (cfg.controller.actuator_lag, cfg.controller.actuator_delay) == (0.05, 0.02)


def test_targets_refuse_delays_with_the_delay_margin(tmp_path, capsys) -> None:
    from excavator_control.tools import cli
    assert cli.main(['targets', '--delay-margin', '--delays', '0.1', '--out',
                     str(tmp_path)]) == 2
    assert cli.main(['targets', '--lags', '2', '--out', str(tmp_path)]) == 2
    assert 'within 0..1 s' in capsys.readouterr().out
