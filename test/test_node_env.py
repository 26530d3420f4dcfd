"""Every node keeps DDS discovery on loopback by itself (``ros2 run`` without our launcher):
importing its module sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the Fast DDS profile
unless the caller chose otherwise. Checked in a fresh interpreter; no DDS is started."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from excavator_control.tools.launcher import NODE_MODULES

#: each case imports a node module (and rclpy) in a fresh interpreter
pytestmark = pytest.mark.dds

PROBE = ('import importlib, json, os, sys; importlib.import_module(sys.argv[1]); '
         'print(json.dumps({k: os.environ.get(k) for k in '
         '("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE")}))')


def _probe(module: str, **env: str) -> dict[str, str | None]:
    base = {k: v for k, v in os.environ.items()
            if k not in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'FASTRTPS_DEFAULT_PROFILES_FILE',
                         'FASTDDS_DEFAULT_PROFILES_FILE', 'EXCAVATOR_DDS_PROFILE')}
    run = subprocess.run([sys.executable, '-c', PROBE, module], env={**base, **env},
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize('node', sorted(NODE_MODULES))
def test_node_sets_loopback_discovery(node: str) -> None:
    got = _probe(NODE_MODULES[node])
    assert got['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert got['FASTRTPS_DEFAULT_PROFILES_FILE'], 'the Fast DDS profile of the launcher'


def test_user_choice_is_kept() -> None:
    got = _probe(NODE_MODULES['recorder'], ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET',
                 FASTRTPS_DEFAULT_PROFILES_FILE='/etc/mine.xml')
    assert got == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
                   'FASTRTPS_DEFAULT_PROFILES_FILE': '/etc/mine.xml'}
