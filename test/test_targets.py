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
