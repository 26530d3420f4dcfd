"""What a run reports: its progress, ``summary.json``'s recording and metrics parts, the
printed summary and the exit status of ``excavator run``."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

from ..core.interfaces import JOINT_STATES, resolve
from ..core.params import yaml_load
from .processes import STOP_TIMEOUTS, Proc


class Progress:
    """The run's progress in sim seconds: a tqdm bar on a terminal (stderr), otherwise (logs,
    CI, a pipe) a plain line at most every ``every`` s of wall time and at the end."""

    def __init__(self, total: float, desc: str, print_fn: Callable[[str], None] = print,
                 every: float = 5.0, tty: bool | None = None) -> None:
        self.total, self.desc, self.print_fn, self.every = round(total, 6), desc, print_fn, every
        self.bar: Any = None
        self.t0 = time.monotonic()
        self._next = self.t0 + every
        self._last = -1.0
        if sys.stderr.isatty() if tty is None else tty:
            try:
                from tqdm import tqdm
                tqdm.monitor_interval = 0      # no monitor thread: the next run may fork
                self.bar = tqdm(total=self.total, unit='s sim', desc=desc,
                                bar_format='{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/'
                                '{total:.2f} s sim [{elapsed}<{remaining}]', leave=True)
            except ImportError:  # pragma: no cover
                self.bar = None

    def update(self, t: float) -> None:
        t = min(t, self.total)
        if self.bar is not None:
            self.bar.n = t
            self.bar.refresh()
            return
        now = time.monotonic()
        if (now >= self._next or t >= self.total) and t != self._last:
            self._next = now + self.every
            self._last = t
            pct = 100.0 * t / self.total if self.total else 100.0
            self.print_fn(f'{self.desc}: {t:.2f}/{self.total:.2f} s sim ({pct:.0f} %), '
                          f'{now - self.t0:.1f} s')

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def recorder_states(log: Path) -> int | None:
    """The last ``recorder: states N`` of a recorder's log (None if there is none)."""
    try:
        lines = log.read_text(errors='replace').splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith('recorder: states '):
            try:
                return int(line.split()[-1])
            except ValueError:
                return None
    return None


def bag_states(bag: Path, namespace: str = '') -> int | None:
    """joint_states messages (of the loop in ``namespace``) in the bag's closed splits (its
    metadata.yaml; None if none)."""
    topic = resolve(JOINT_STATES, namespace or '/')
    try:
        info = yaml_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        return sum(int(t['message_count']) for t in info['topics_with_message_count']
                   if t['topic_metadata']['name'] == topic)
    except (OSError, KeyError, TypeError, ValueError):
        return None


def recording_summary(bag: Path, rec: Proc | None, exit_code: int | None,
                      published: int | None, died: dict[str, Any] | None,
                      m: dict[str, Any] | None, scan: 'RecordingScan | None',
                      namespace: str = '', compression: str | None = None,
                      duration: float | None = None) -> dict[str, Any]:
    """``summary.json``'s ``recording``: how much the bag holds, whether the recorder
    lived to the end, the bad content it counted and its CPU time (its ``recorder: done``
    line), the bag's size in bytes and per second of the run's ``duration``."""
    done: dict[str, Any] = {}
    if rec is not None:
        try:
            for line in reversed(rec.log.read_text(errors='replace').splitlines()):
                if line.startswith('recorder: done '):
                    done = json.loads(line[len('recorder: done '):])
                    break
        except (OSError, json.JSONDecodeError):
            pass
    in_bag = bag_states(bag, namespace)
    size = sum(p.stat().st_size for p in bag.rglob('*') if p.is_file()) if bag.is_dir() else 0
    out: dict[str, Any] = {
        'states_published': published, 'states_in_bag': in_bag,
        'states_analysed': m.get('n_states') if m else None,
        'complete': (died is None and exit_code == 0 and in_bag is not None
                     and published is not None and in_bag >= published),
        'recorder_exit_code': exit_code, 'recorder_died': died,
        'bad_content': done.get('issues_total'), 'bad_content_by_topic': done.get('issues'),
        'metrics_read': 'scan' if scan is not None and scan.used else 'bag',
        'messages_read_during_run': scan.at_plant_end if scan is not None else 0,
        'compression': done.get('compression', compression), 'recorder_cpu_s': done.get('cpu_s'),
        'bag_bytes': size, 'bag_bytes_per_s': size / duration if size and duration else None}
    if died is not None:
        out['recover'] = f'excavator bag recover {bag}'
    return out


def controller_report(log: Path) -> dict[str, Any] | None:
    try:
        for line in reversed(log.read_text(errors='replace').splitlines()):
            if line.startswith('controller: done '):
                return json.loads(line[len('controller: done '):])
    except (OSError, json.JSONDecodeError):
        pass
    return None


def import_analysis() -> None:
    try:
        from .. import analysis  # noqa: F401
    except ImportError:
        pass


class RecordingScan:
    """Reads the bag's closed splits while a lockstep loop runs (:class:`analysis.BagScan`,
    at most every 0.2 s) and while the nodes stop, so that the metrics at the end only read
    what is left: measured on a 6 s run, the summary's metrics took 0.26 s instead of 0.38 s
    (median of 4 interleaved pairs; before E was computed on all states at once). Any error:
    given up, and the metrics read the whole bag as ``excavator analyze`` does."""

    def __init__(self, bag: Path, namespace: str = '', every: float = 0.2) -> None:
        self.bag = bag
        self.namespace = namespace
        self.every = every
        self.scan: Any = None
        self.failed = False
        self.used = False              # load() gave the Run
        self.at_plant_end = 0          # messages read by the time the plant finished
        self._next = 0.0

    @property
    def messages(self) -> int:
        return self.scan.messages if self.scan is not None else 0

    def poll(self, now: float | None = None) -> None:
        """Read the newly closed splits; with ``now``, at most every ``every`` seconds."""
        if self.failed or (now is not None and now < self._next):
            return
        self._next = (time.monotonic() if now is None else now) + self.every
        try:
            if self.scan is None:
                from ..analysis import BagScan
                self.scan = BagScan(self.bag, namespace=self.namespace or None)
            self.scan.poll()
        except Exception:  # noqa: BLE001 - the metrics fall back to reading the bag
            self.failed = True
            self.scan = None

    def load(self) -> Any:
        """The Run of the finished bag, or None if scanning failed (read it whole then)."""
        if self.failed or self.scan is None:
            return None
        try:
            run = self.scan.load()
        except Exception:  # noqa: BLE001
            self.failed = True
            return None
        self.used = True
        return run


def run_metrics(bag: Path, print_fn: Callable[[str], None],
                scan: RecordingScan | None = None, namespace: str = '') -> dict[str, Any] | None:
    try:
        from .. import analysis
        fn = getattr(analysis, 'metrics_for_bag')
    except (ImportError, AttributeError):
        return None
    try:
        run = scan.load() if scan is not None else None
        if run is not None:
            return analysis.metrics(run)
        return fn(bag, namespace=namespace or None)
    except Exception as exc:  # noqa: BLE001 - metrics are a bonus; the run itself is done
        print_fn(f'warning: metrics of {bag} failed: {exc}')
        return {'error': str(exc)}


def format_summary(s: dict[str, Any]) -> str:
    t = s.get('timing', {})
    where = f' in {s["namespace"]}' if s.get('namespace', '/') != '/' else ''
    lines = [f'{s["preset"]} ({s["mode"]}, period {s["period"]:g} s, {s["duration"]:g} s)'
             f'{where}: {s["status"]}']
    if s.get('error'):
        lines.append(s['error'])

    def f(v: Any, spec: str) -> str:
        return '-' if v is None else format(v, spec)
    lines.append(f'  wall {f(t.get("wall_s"), ".2f")} s (until connected '
                 f'{f(t.get("startup_s"), ".2f")} s after the plant started, loop '
                 f'{f(t.get("loop_wall_s"), ".2f")} s, stop {f(t.get("stop_s"), ".2f")} s), '
                 f'real-time factor {f(t.get("rtf_total"), ".2f")} whole run / '
                 f'{f(t.get("rtf_loop"), ".2f")} loop, {f(t.get("steps_per_s"), ".0f")} steps/s')
    minutes = t.get('on_time_per_minute') or []
    worst = (f' (worst minute {min(minutes):.2%}, minute {minutes.index(min(minutes)) + 1} '
             f'of {len(minutes)})' if len(minutes) > 1 else '')
    lines.append(f'  steps {t.get("steps")}, late {t.get("late_steps")}, missed '
                 f'{t.get("missed_steps")}, on time {f(t.get("on_time"), ".2%")}{worst}')
    if t.get('recorder_waits'):
        n = t['recorder_waits']
        lines.append(f'  the loop waited for the recorder {n} time{"s" if n != 1 else ""} '
                     f'({f(t.get("recorder_wait_s"), ".3f")} s in all; plant '
                     'sync.recorder_lag)')
    c = s.get('controller') or {}
    if c:
        lines.append(f'  controller: {c.get("answered")} states answered, rejected '
                     f'{c.get("rejected_total")} {c.get("rejected") or ""}')
    m = s.get('metrics')
    if m and 'per_joint' in m:
        for j, v in m['per_joint'].items():
            lines.append(f'  {j:<14} rms error {v.get("rms_error_rad", 0):.4g} rad, max '
                         f'{v.get("max_error_rad", 0):.4g} rad')
        tip = m.get('tip', {})
        if tip.get('max_error_cm') is not None:
            lines.append(f'  tip max error {tip["max_error_cm"]:.3g} cm')
    for name, sig in (s.get('stop_escalated') or {}).items():
        lines.append(f'  WARNING: {name} did not exit within {STOP_TIMEOUTS[0]:g} s of SIGINT: '
                     f'{sig} sent (exit code {(s.get("exit_codes") or {}).get(name)}; its log: '
                     f'{Path(s["out"]) / "logs" / (name + ".log")})')
    rec = s.get('recording')
    if rec and rec.get('recorder_died'):
        d = rec['recorder_died']
        lines.append(f'  WARNING: the recorder exited with {d.get("exit_code")} during the run '
                     f'(after {d.get("states_taken")} states); the loop went on; the bag holds '
                     f'{rec.get("states_in_bag")} of the {rec.get("states_published")} published '
                     f'states (its closed splits); `{rec.get("recover")}` salvages the rest')
    elif rec and not rec.get('complete'):
        lines.append(f'  WARNING: the bag holds {rec.get("states_in_bag")} of the '
                     f'{rec.get("states_published")} published states (the recorder fell '
                     f'behind or exited with {rec.get("recorder_exit_code")})')
    if rec and rec.get('bad_content'):
        lines.append(f'  recorder: {rec["bad_content"]} message(s) with bad content, by topic '
                     f'and reason: {rec.get("bad_content_by_topic")}')
    if s.get('bag'):
        size = (f' ({rec["bag_bytes"] / 1e6:.2f} MB, {rec["bag_bytes_per_s"] / 1e3:.0f} kB/s, '
                f'chunks {rec.get("compression")})' if rec and rec.get('bag_bytes_per_s')
                else '')
        lines.append(f'  bag: {s["bag"]}{size}')
    lines.append(f'  summary: {Path(s["out"]) / "summary.json"}')
    return '\n'.join(lines)


#: ``excavator run``'s exit status (also in its ``--help``)
RUN_EXIT_STATUS = '''exit status:
  0  the loop ran to the end (and, recorded, the bag holds every published state)
  1  the run failed (a node exited, the plant diverged, timeout) or was interrupted
  2  bad arguments or parameters (nothing was started)
  3  the loop ran to the end but the recording is incomplete: the recorder exited during
     the run (the loop goes on without it) or missed states; summary.json "recording"
     says how many states the bag holds (`excavator bag recover DIR/bag` after a kill)'''


def exit_status(s: dict[str, Any]) -> int:
    """:data:`RUN_EXIT_STATUS` of a run's summary."""
    if s['status'] != 'ok':
        return 1
    rec = s.get('recording')
    return 3 if rec is not None and not rec.get('complete') else 0
