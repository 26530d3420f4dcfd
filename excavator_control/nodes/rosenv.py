"""The ROS environment of every process we start: loopback discovery, a domain of our own,
the Fast DDS timing profile (docs/BRIDGE.md, "The ROS environment"). No rclpy import: the
launcher and the tools use it before any node exists."""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

_DOMAIN_LOCKS: list[Any] = []


def reserve_domain_id(lo: int, hi: int, seed: int | None = None) -> int:
    """A ROS_DOMAIN_ID in lo..hi not used by another of our runs on this machine.

    Starts at ``lo + seed % n`` (seed: the process id) and takes the first id whose lock
    file (``<tmp>/excavator-ros-domain-<id>.lock``) it can lock; the lock is held until
    the process exits. Other ROS users do not take these locks: the range keeps us
    away from the usual small ids.
    """
    import fcntl
    import tempfile
    n = hi - lo + 1
    seed = os.getpid() if seed is None else seed
    for i in range(n):
        d = lo + (seed + i) % n
        fh = open(Path(tempfile.gettempdir()) / f'excavator-ros-domain-{d}.lock', 'a')
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _DOMAIN_LOCKS.append(fh)
        return d
    return lo + seed % n


#: Fast DDS default profiles, timing only: participants announced every 0.25 s, writers'
#: heartbeats every 50 ms (docs/BRIDGE.md, "The ROS environment").
FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<!-- excavator_control: faster discovery and reliable repair on this host -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="excavator_control_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>10</sec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>250000000</nanosec></leaseAnnouncement>
          <initialAnnouncements>
            <count>10</count>
            <period><sec>0</sec><nanosec>50000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="excavator_control_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""


def fastdds_profile() -> Path:
    """:data:`FASTDDS_PROFILE` as a file in the temp directory (written once)."""
    import hashlib
    import tempfile
    digest = hashlib.sha1(FASTDDS_PROFILE.encode()).hexdigest()[:10]
    path = Path(tempfile.gettempdir()) / f'excavator_control-fastdds-{digest}.xml'
    if not path.exists():
        tmp = path.with_suffix(f'.{os.getpid()}.tmp')
        tmp.write_text(FASTDDS_PROFILE)
        os.replace(tmp, path)
    return path


def ensure_ros_env(env: Any) -> Any:
    """In place: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless set, and the discovery
    profile (:data:`FASTDDS_PROFILE`) unless a Fast DDS profile is set or
    ``EXCAVATOR_DDS_PROFILE=0``. Used for the launcher's children, by every node for
    itself and by the test fixtures."""
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    profile_set = env.get('FASTRTPS_DEFAULT_PROFILES_FILE') or \
        env.get('FASTDDS_DEFAULT_PROFILES_FILE')
    if not profile_set and env.get('EXCAVATOR_DDS_PROFILE', '1') != '0':
        try:
            env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(fastdds_profile())
        except OSError:
            pass
    return env


def ros_env(base: dict[str, str] | None = None, log_dir: Path | None = None) -> dict[str, str]:
    """The environment of the node processes: loopback discovery and a domain of our own."""
    env = ensure_ros_env(dict(os.environ if base is None else base))
    if not env.get('ROS_DOMAIN_ID'):
        env['ROS_DOMAIN_ID'] = str(reserve_domain_id(101, 200))
    if log_dir is not None and not env.get('ROS_LOG_DIR'):
        env['ROS_LOG_DIR'] = str(log_dir)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def rclpy_initialised() -> bool:
    """True if this process has an initialised rclpy context (or rclpy cannot tell); rclpy
    is not imported to find out."""
    if 'rclpy' not in sys.modules:
        return False
    try:
        from rclpy.utilities import get_default_context
        return bool(get_default_context().ok())
    except Exception:  # noqa: BLE001
        return True
