"""Which of a run's expected states the analysis has (:func:`time_base`: the run's window;
:func:`coverage`: ``metrics()['states']``, a missing start, gaps, a missing end): docs/ANALYSIS.md,
"The run's states and its time base"."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, TypeVar

import numpy as np

from ..core import interfaces as itf
from .reader import Run

#: a step between consecutive analysed states longer than this many periods is a gap
GAP_PERIODS = 1.5
#: a median step this far (relative) from loop.period is noted
PERIOD_TOLERANCE = 0.1
T = TypeVar('T')


def cached(fn: Callable[[Run], T]) -> Callable[[Run], T]:
    """``fn(run)`` computed once per run: kept in ``run.cache`` under ``fn``'s name."""
    @functools.wraps(fn)
    def once(run: Run) -> T:
        if fn.__name__ not in run.cache:
            run.cache[fn.__name__] = fn(run)
        return run.cache[fn.__name__]
    return once


@dataclass(frozen=True)
class TimeBase:
    """The run's window in the states' clock (integer ns) and where its start came from."""

    origin_ns: int          # the run's first state (t = 0 of the run)
    end_ns: int             # the run's last state: origin + loop.duration
    plan_start_ns: int      # "after settling" counts from here
    period_ns: int
    expected: int           # states k = 0 .. N
    source: str             # 'trajectory', 'config' or 'first state'
    note: str = ''


@cached
def time_base(run: Run) -> TimeBase:
    """The run's window (docs/ANALYSIS.md, "the run's states")."""
    cfg = run.cfg
    h = itf.seconds_ns(cfg.loop.period)
    if not run.has_config:
        return _time_base_unconfigured(run, h)
    n = int(round(cfg.loop.duration / cfg.loop.period))
    offset = itf.seconds_ns(cfg.planner.start_time)
    if run.trajectory is not None:
        plan_ns, source = run.trajectory.start_ns, 'trajectory'
    else:
        plan_ns, source = offset, 'config'
    origin = plan_ns - offset
    end = origin + n * h
    first, last = int(run.t_ns[0]), int(run.t_ns[-1])
    note = ''
    if last < origin or first > end:
        where = (f'{run.trajectory_topic} stamp' if source == 'trajectory'
                 else 'planner.start_time, no trajectory recorded')
        note = (f'the plan\'s start {plan_ns / itf.NS_PER_S:.6g} s ({where}) puts the run at '
                f'{origin / itf.NS_PER_S:.6g}–{end / itf.NS_PER_S:.6g} s, outside the analysed '
                f'states ({first / itf.NS_PER_S:.6g}–{last / itf.NS_PER_S:.6g} s): the run is '
                'taken to start at the first analysed state')
        origin, source = first, 'first state'
        end = origin + n * h
        plan_ns = origin + offset
    return TimeBase(origin, end, plan_ns, h, n + 1, source, note)


def _time_base_unconfigured(run: Run, h: int) -> TimeBase:
    """The window of a run without configuration: from the recorded plan's start (when it is
    among the states) or the first analysed state to the last analysed state."""
    first, last = int(run.t_ns[0]), int(run.t_ns[-1])
    note = (f'no configuration: loop.period taken as the median step of the states '
            f'({h / 1e6:.6g} ms); the run is taken to end at the last analysed state')
    if run.trajectory is not None and first - h <= run.trajectory.start_ns <= last:
        origin, source = run.trajectory.start_ns, 'trajectory'
    else:
        origin, source = first, 'first state'
    n = max(0, int(round((last - origin) / h)))
    return TimeBase(origin, origin + n * h, origin, h, n + 1, source, note)


@cached
def run_time(run: Run) -> np.ndarray:
    """The states' times in the run's time, stamp − origin [s] (the stamps in a simulated
    run, whose origin is 0)."""
    return (run.t_ns - time_base(run).origin_ns) / itf.NS_PER_S


def sample_period(t: np.ndarray) -> float:
    """The median step of the times ``t`` (NaN for fewer than two)."""
    d = np.diff(t)
    return float(np.median(d)) if len(d) else math.nan


def _inside(stamps: np.ndarray, lo: int, hi: int) -> int:
    """How many of the sorted ``stamps`` lie in [lo, hi]."""
    return int(np.searchsorted(stamps, hi, side='right') - np.searchsorted(stamps, lo))


def _range(run: Run, first_ns: int, last_ns: int, missing: int) -> dict[str, Any]:
    return {'missing': missing, 'first_s': first_ns / itf.NS_PER_S,
            'last_s': last_ns / itf.NS_PER_S,
            'recorded': _inside(run.recorded_t_ns, first_ns, last_ns),
            'answered': _inside(run.answered_t_ns, first_ns, last_ns)}


@cached
def coverage(run: Run) -> dict[str, Any]:
    """The coverage of the run's expected states."""
    tb = time_base(run)
    h = tb.period_ns
    t = run.t_ns
    inside = t[(t >= tb.origin_ns) & (t <= tb.end_ns)]
    start = end = None
    ranges: list[dict[str, Any]] = []
    if len(inside) == 0:
        start = _range(run, tb.origin_ns, tb.end_ns, tb.expected)
    else:
        lead = int(inside[0]) - tb.origin_ns
        if lead > h / 2:
            start = _range(run, tb.origin_ns, int(inside[0]) - h, max(1, round(lead / h)))
        tail = tb.end_ns - int(inside[-1])
        if tail > h / 2:
            end = _range(run, int(inside[-1]) + h, tb.end_ns, max(1, round(tail / h)))
        for k in np.flatnonzero(np.diff(inside) > GAP_PERIODS * h):
            a, b = int(inside[k]), int(inside[k + 1])
            ranges.append(_range(run, a + h, b - h, max(1, round((b - a) / h) - 1)))
    median = sample_period(t) / itf.NS_PER_S
    out = {
        'period_s': h / itf.NS_PER_S,
        'origin_s': tb.origin_ns / itf.NS_PER_S,
        'end_s': tb.end_ns / itf.NS_PER_S,
        'plan_start_s': tb.plan_start_ns / itf.NS_PER_S,
        'plan_start_source': tb.source,
        'plan_topic': run.trajectory_topic or None,
        'namespace': run.namespace,
        'expected': tb.expected,
        'recorded': int(len(run.recorded_t_ns)),
        'answered': int(len(run.answered_t_ns)),
        'analysed': int(len(t)),
        'analysed_in_run': int(len(inside)),
        'before_run': int(np.count_nonzero(t < tb.origin_ns)),
        'after_run': int(np.count_nonzero(t > tb.end_ns)),
        'missing': tb.expected - int(len(inside)),
        'fraction_analysed': len(inside) / tb.expected,
        'missing_at_start': start,
        'gaps': {'count': len(ranges), 'missing': sum(r['missing'] for r in ranges),
                 'ranges': ranges},
        'missing_at_end': end,
        'hold_outputs': int(run.hold_outputs),
        'median_step_s': median if math.isfinite(median) else None,
        'notes': [tb.note] if tb.note else [],
    }
    period = out['period_s']
    if math.isfinite(median) and abs(median - period) > PERIOD_TOLERANCE * period:
        out['notes'].append(f'the analysed states are {median * 1e3:.4g} ms apart (median), '
                            f'loop.period is {period * 1e3:.4g} ms: states are counted '
                            'with loop.period')
    return out


def _span(r: dict[str, Any], origin: float, ns: str) -> str:
    """A range of missing states, in the run's time, and what the bag has of them (recorded
    but not answered, or vice versa)."""
    parts = [f'{r[key]} on {itf.resolve(topic, ns)}' for key, topic in
             (('recorded', itf.JOINT_STATES), ('answered', itf.REFERENCE)) if r[key]]
    return (f'{r["missing"]} (t = {r["first_s"] - origin:.3f}–{r["last_s"] - origin:.3f} s)'
            + (f' [{", ".join(parts)}]' if parts else ''))


def coverage_lines(cov: dict[str, Any], max_ranges: int = 10) -> list[str]:
    """The coverage as sentences (for the text table and report.md); every count is given,
    and gap ranges beyond ``max_ranges`` are counted (the JSON lists them all). Times are
    the run's, t = stamp − ``origin_s`` (the JSON has the stamps)."""
    pct = 100.0 * cov['fraction_analysed']
    t0 = cov['origin_s']
    ns = cov.get('namespace', '/')
    where = {'trajectory': f'the {cov.get("plan_topic") or itf.TRAJECTORY} stamp',
             'config': 'planner.start_time',
             'first state': 'the first analysed state'}[cov['plan_start_source']]
    lines = [f'analysed {cov["analysed_in_run"]} of the {cov["expected"]} expected states '
             f'({pct:.1f} %; run t = 0–{cov["end_s"] - t0:.3f} s from stamp {t0:.3f} s, every '
             f'{cov["period_s"] * 1e3:g} ms; plan start t = {cov["plan_start_s"] - t0:.3f} s '
             f'from {where}); in the bag: {cov["recorded"]} states on '
             f'{itf.resolve(itf.JOINT_STATES, ns)}, {cov["answered"]} answered on '
             f'{itf.resolve(itf.REFERENCE, ns)}, {cov["hold_outputs"]} HOLD outputs']
    if cov['missing_at_start']:
        r = cov['missing_at_start']
        lines.append(f'missing at the start: {_span(r, t0, ns)}')
    g = cov['gaps']
    if g['count']:
        shown = ', '.join(_span(r, t0, ns) for r in g['ranges'][:max_ranges])
        more = g['count'] - min(g['count'], max_ranges)
        rest = f', and {more} more (all in the JSON)' if more else ''
        lines.append(f'{g["count"]} gap(s) inside the run, {g["missing"]} states in all: '
                     f'{shown}{rest}')
    if cov['missing_at_end']:
        r = cov['missing_at_end']
        lines.append(f'missing at the end (the recording covers less than the run): '
                     f'{_span(r, t0, ns)}')
    if cov['before_run'] or cov['after_run']:
        lines.append(f'also analysed: {cov["before_run"]} state(s) before the run\'s start and '
                     f'{cov["after_run"]} after its end')
    lines += cov['notes']
    return lines
