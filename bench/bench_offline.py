"""Whole-command time of ``excavator offline`` vs a plain numpy-per-step implementation.

    .venv/bin/python bench/bench_offline.py [--repeat 5] [--no-write]

First the package is byte-compiled (``make pyc``) and the compiled kernel's cache warmed
(``excavator offline --warm``), then these are timed as subprocesses from start-up to exit,
interleaved round by round, median of ``--repeat``:

* ``excavator offline --preset paper_smc --out TMP`` — the paper scenario (6 s dig +
  1 s hold, loop.duration 7 s) at 1 ms, planning, simulation *and* the MCAP bag, with
  ``--kernel compiled`` on the warm cache (the command says which kernel ran and how long
  its simulation took, which is read from its output);
* the same with ``--kernel interpreted`` (no numba imported), which the default ``auto``
  runs for a run this short (``kernel_cache.AUTO_MIN_STATES``);
* ``python bench/bench_offline.py --numpy-run TMP`` — the same loop written the
  straightforward numpy way: D, C, G as ``np.array`` 3×3 / 3 per call,
  ``np.linalg.solve``, RK4 on arrays, the quintic Hermite reference and the SMC law
  with arrays; it writes its arrays with ``np.savez`` (no bag).

The plain numpy loop is also timed in-process (plan + loop, median of 3), and the
simulation inside the whole compiled command (plan + simulate, as it prints it) is compared
with it. Targets: the whole compiled command no slower than
1.1–1.3 s (median ≤ 1.3 s) and its simulation ≥ 20× faster than the plain numpy loop.
Writes the section ``bench_offline`` of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from sections import write_section

ROOT = Path(__file__).resolve().parent.parent
MARK = 'bench_offline'
#: the libraries a bag needs (numpy, rosbags' writer and its type store; bagio builds its
#: store of the loop's types on that, without rosbags' whole Jazzy store)
LIBS_IMPORT = ('import numpy; from rosbags.rosbag2 import Writer; '
               'from rosbags.typesys.store import Typestore')
#: what numba's BLAS check would import, without ``offline._preload_blas``, against numpy alone
BLAS_IMPORT = ('import numpy; import scipy.linalg', 'import numpy')
#: what ``excavator offline`` imports of ours before it runs (with the bag writer)
STARTUP = ('import excavator_control.tools.cli, excavator_control.tools.offline_cli, '
           'excavator_control.sim.offline, excavator_control.messages.bagio')
#: targets: the whole command no slower than 1.1-1.3 s, its simulation >= 20x
#: faster than the plain numpy loop
WHOLE_TARGET = 1.3
SIM_TARGET = 20.0


# -- the plain numpy implementation ---------------------------------------------------------------
def numpy_run(out: Path, preset: str = 'paper_smc') -> None:
    """The offline loop of ``preset`` with numpy arrays at every step (paper soil form)."""
    sys.path.insert(0, str(ROOT))
    from excavator_control.core.controller import build_plan
    from excavator_control.core.params import load_preset
    cfg = load_preset(preset)
    plan = build_plan(cfg)
    m, c, soil, task, pp = cfg.machine, cfg.controller, cfg.soil, cfg.planner, cfg.plant
    tr = plan.trajectory
    t_pts = (np.array(tr.times_ns, dtype=np.int64) + tr.start_ns)
    P, V, A = tr.positions, tr.velocities, tr.accelerations
    mbo, mst, mbu = m.m_boom, m.m_stick, m.m_bucket
    coeffs = np.array(soil.coeffs_kn) * 1000.0
    cd, sd = np.cos(soil.delta), np.sin(soil.delta)

    def inertia(q, p_m):
        mbo_, mst_, mbu_, ibo, ist, ibu = p_m
        _, q3, q4 = q
        c3, c3a = np.cos(q3), np.cos(q3 + m.alpha3)
        c4a, c34a = np.cos(q4 + m.alpha4), np.cos(q3 + q4 + m.alpha4)
        d33 = ibu + mbu_ * m.r4 ** 2
        d23 = d33 + mbu_ * m.a3 * m.r4 * c4a
        d22 = d33 + ist + mst_ * m.r3 ** 2 + mbu_ * m.a3 ** 2 + 2 * mbu_ * m.a3 * m.r4 * c4a
        d13 = d23 + mbu_ * m.a2 * m.r4 * c34a
        d12 = (d13 + ist + mst_ * (m.r3 ** 2 + m.a2 * m.r3 * c3a)
               + mbu_ * (m.a3 ** 2 + m.a2 * m.a3 * c3 + m.a3 * m.r4 * c4a))
        d11 = (d22 + ibo + mbo_ * m.r2 ** 2 + (mst_ + mbu_) * m.a2 ** 2
               + 2 * mst_ * m.a2 * m.r3 * c3a
               + 2 * mbu_ * m.a2 * m.a3 * c3 + 2 * mbu_ * m.a2 * m.r4 * c34a)
        return np.array([[d11, d12, d13], [d12, d22, d23], [d13, d23, d33]])

    def coriolis(q, qd, p_m):
        _, mst_, mbu_ = p_m[:3]
        _, q3, q4 = q
        v2, v3, v4 = qd
        s3, s3a = np.sin(q3), np.sin(q3 + m.alpha3)
        s4a, s34a = np.sin(q4 + m.alpha4), np.sin(q3 + q4 + m.alpha4)
        h = mst_ * m.a2 * m.r3 * s3a + mbu_ * m.a2 * m.a3 * s3 + mbu_ * m.a2 * m.r4 * s34a
        pq = mbu_ * m.a2 * m.r4 * s34a + mbu_ * m.a3 * m.r4 * s4a
        q4c = mbu_ * m.a3 * m.r4 * s4a
        return np.array([[-h * v3 - pq * v4, -h * (v2 + v3) - pq * v4, -pq * (v2 + v3 + v4)],
                         [h * v2 - q4c * v4, -q4c * v4, -q4c * (v2 + v3 + v4)],
                         [pq * v2 + q4c * v3, q4c * (v2 + v3), 0.0]])

    def gravity(q, p_m):
        mbo_, mst_, mbu_ = p_m[:3]
        q2, q3, q4 = q
        g4 = mbu_ * m.g * m.r4 * np.cos(q2 + q3 + q4 + m.alpha4)
        g3 = mbu_ * m.g * m.a3 * np.cos(q2 + q3) + g4 + mst_ * m.g * m.r3 * np.cos(
            q2 + q3 + m.alpha3)
        g2 = ((mbu_ + mst_) * m.g * m.a2 * np.cos(q2) + g3
              + mbo_ * m.g * m.r2 * np.cos(q2 + m.alpha2))
        return np.array([g2, g3, g4])

    def soil_torque(q, t, scale):
        if soil.form == 'none' or t < soil.start_time or t > soil.start_time + soil.duration:
            return np.zeros(3)
        f = scale * np.polyval(coeffs, t - soil.start_time)
        ft, fn = f * cd, f * sd
        a, b = q[0] - task.theta_dg, q[0] + q[1] - task.theta_dg
        return np.array([m.a2 * (ft * np.sin(a) + fn * np.cos(a)),
                         m.a3 * (ft * np.sin(b) + fn * np.cos(b)),
                         -m.a4 * (ft * np.sin(task.theta_b) + fn * np.cos(task.theta_b))])

    true_m = (mbo, mst, mbu, m.i_boom, m.i_stick, m.i_bucket)
    fric = np.array([m.b_boom, m.b_stick, m.b_bucket])

    def f(t, x, tau):
        q, qd = x[:3], x[3:]
        rhs = (tau - pp.soil_scale * soil_torque(q, t, 1.0) - coriolis(q, qd, true_m) @ qd
               - gravity(q, true_m) - fric * qd)
        return np.concatenate([qd, np.linalg.solve(inertia(q, true_m), rhs)])

    def reference(t_ns):
        if t_ns <= t_pts[0]:
            return (P[0], V[0], A[0]) if t_ns == t_pts[0] else (P[0], V[0] * 0, A[0] * 0)
        if t_ns >= t_pts[-1]:
            if t_ns == t_pts[-1]:
                return P[-1], V[-1], A[-1]
            return P[-1], V[-1] * 0, A[-1] * 0
        i = int(np.searchsorted(t_pts, t_ns, side='right')) - 1
        h = (t_pts[i + 1] - t_pts[i]) / 1e9
        u = (t_ns - t_pts[i]) / (t_pts[i + 1] - t_pts[i])
        p0, v0, a0, p1, v1, a1 = P[i], V[i], A[i], P[i + 1], V[i + 1], A[i + 1]
        dp = p1 - p0
        c0, c1, c2 = p0, v0 * h, 0.5 * a0 * h * h
        c3 = 10 * dp - (6 * v0 + 4 * v1) * h - (1.5 * a0 - 0.5 * a1) * h * h
        c4 = -15 * dp + (8 * v0 + 7 * v1) * h + (1.5 * a0 - a1) * h * h
        c5 = 6 * dp - 3 * (v0 + v1) * h - 0.5 * (a0 - a1) * h * h
        pos = c0 + u * (c1 + u * (c2 + u * (c3 + u * (c4 + u * c5))))
        vel = (c1 + u * (2 * c2 + u * (3 * c3 + u * (4 * c4 + u * 5 * c5)))) / h
        acc = (2 * c2 + u * (6 * c3 + u * (12 * c4 + u * 20 * c5))) / (h * h)
        return pos, vel, acc

    lam, kp, ki = np.array(c.lambda_), np.array(c.kp), np.array(c.ki)
    nom_m = true_m
    asmc = c.law == 'asmc'
    ks = np.array(c.ks if not asmc else c.ks0, dtype=float)
    gamma = np.array(c.gamma)
    integral = np.zeros(3)
    period_ns = int(round(cfg.loop.period * 1e9))
    n = int(round(cfg.loop.duration / cfg.loop.period)) + 1
    x = np.array(list(pp.initial_position) + list(pp.initial_velocity), dtype=float)
    qs, taus = np.empty((n, 3)), np.empty((n, 3))
    h = period_ns / 1e9
    for k in range(n):
        t_ns = k * period_ns
        t = t_ns / 1e9
        dt = 0.0 if k == 0 else h
        q, qd = x[:3], x[3:]
        qd_d_pos, qd_d, qdd_d = reference(t_ns)
        e, ed = qd_d_pos - q, qd_d - qd
        s = ed + lam * e
        qd_r, qdd_r = qd_d + lam * e, qdd_d + lam * ed
        tau_m = (c.nominal_d * inertia(q, nom_m) @ qdd_r
                 + c.nominal_c * coriolis(q, qd, nom_m) @ qd_r + c.nominal_g * gravity(q, nom_m)
                 + c.nominal_soil * soil_torque(q, t, 1.0))
        phi = np.tanh(0.5 * c.sigmoid_slope * s) if asmc else np.sign(s)
        integral = integral + s * dt
        if asmc:
            ks = ks + dt * gamma * s * phi
        tau = tau_m + kp * s + ki * integral + ks * phi
        qs[k], taus[k] = q, tau
        if k < n - 1:
            h2 = 0.5 * h
            a = f(t, x, tau)
            b = f(t + h2, x + h2 * a, tau)
            cc = f(t + h2, x + h2 * b, tau)
            d = f(t + h, x + h * cc, tau)
            x = x + h / 6.0 * (a + 2.0 * (b + cc) + d)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / 'numpy_run.npz', q=qs, tau=taus)


# -- timing ---------------------------------------------------------------------------------------
SIMULATED = re.compile(r'simulated (\d+) steps in ([0-9.]+) s \(plan ([0-9.]+) s included\) on '
                       r'the (compiled|interpreted) kernel(?: \(its machine code '
                       r'(?:loaded|compiled) before, in ([0-9.]+) s\))?')


#: CPU seconds (user + system) of each command run by :func:`_run`, in order
CPU: list[float] = []


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(cmd: list[str], env: dict) -> tuple[float, str]:
    """One subprocess, start to exit: (seconds, its stdout); TMP is a fresh directory. Its
    CPU seconds go to :data:`CPU` (on a shared machine the wall time also holds the waits
    for a core)."""
    with tempfile.TemporaryDirectory() as tmp:
        full = [a.replace('TMP', str(Path(tmp) / 'out')) for a in cmd]
        c0 = _cpu_children()
        t0 = time.perf_counter()
        run = subprocess.run(full, check=True, stdout=subprocess.PIPE, text=True, env=env,
                             cwd=ROOT)
        t = time.perf_counter() - t0
        CPU.append(_cpu_children() - c0)
        return t, run.stdout


def _time(cmd: list[str], repeat: int, env: dict) -> tuple[float, list[float]]:
    times = [_run(cmd, env)[0] for _ in range(repeat)]
    return statistics.median(times), times


def _time_rounds(cmds: dict[str, list[str]], repeat: int, env: dict
                 ) -> dict[str, tuple[list[float], list[str]]]:
    """Each command once per round, ``repeat`` rounds (a load that changes during the bench
    falls on all of them alike): name -> (seconds of each run, stdout of each run)."""
    out: dict[str, tuple[list[float], list[str]]] = {k: ([], []) for k in cmds}
    for _ in range(repeat):
        for name, cmd in cmds.items():
            t, text = _run(cmd, env)
            out[name][0].append(t)
            out[name][1].append(text)
            CPU_OF.setdefault(name, []).append(CPU[-1])
    return out


#: CPU seconds of each run of :func:`_time_rounds`, per command name
CPU_OF: dict[str, list[float]] = {}


def _simulated(texts: list[str]) -> tuple[str, list[float], list[float]]:
    """From ``excavator offline``'s output: the kernel it ran, the seconds of its
    simulation (plan included) and of loading the compiled kernel, per run."""
    kernels, sims, loads = set(), [], []
    for text in texts:
        m = SIMULATED.search(text)
        if m is None:
            raise RuntimeError(f'no "simulated ..." line in:\n{text}')
        kernels.add(m.group(4))
        sims.append(float(m.group(2)))
        loads.append(float(m.group(5) or 0.0))
    if len(kernels) != 1:
        raise RuntimeError(f'the runs used different kernels: {sorted(kernels)}')
    return kernels.pop(), sims, loads


def _fmt(xs: list[float]) -> str:
    return ', '.join(f'{x:.3f}' for x in xs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeat', type=int, default=5)
    ap.add_argument('--no-write', action='store_true')
    ap.add_argument('--numpy-run', type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument('--out', type=Path, default=ROOT / 'docs' / 'BENCHMARKS.md')
    ap.add_argument('--baseline', type=Path, default=None, metavar='DIR',
                    help='also time `excavator offline` of another version of the package in '
                    'the same rounds: DIR holds its excavator_control/, excavator_plant/ and '
                    'config/ (e.g. `git archive COMMIT excavator_control excavator_plant '
                    'config | tar -x -C DIR`)')
    ap.add_argument('--baseline-label', default='', help='what --baseline is (a commit)')
    a = ap.parse_args(argv)
    if a.numpy_run is not None:
        numpy_run(a.numpy_run)
        return 0
    bindir = Path(sys.executable).parent
    exe = bindir / 'excavator'
    env = dict(os.environ, MPLBACKEND='Agg')
    excavator = str(exe) if exe.exists() else 'excavator'
    pkg_cmd = [excavator, 'offline', '--preset', 'paper_smc', '--out', 'TMP']
    np_cmd = [sys.executable, str(Path(__file__).resolve()), '--numpy-run', 'TMP']
    try:
        load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    except OSError:
        load = '?'
    sys.path.insert(0, str(ROOT))
    from excavator_control.tools.sweep import _cpu_model
    info = (f'{os.cpu_count()} CPUs ({_cpu_model()}), Python {platform.python_version()}, '
            f'numpy {np.__version__}; load average at start {load}')
    print(info)
    # what `make pyc` and `excavator offline --warm` do before: no process compiles a module
    # or the kernel while it is timed
    subprocess.run([sys.executable, '-m', 'compileall', '-q', 'excavator_control',
                    'excavator_plant'], check=True, cwd=ROOT, env=env)
    for _ in range(3):      # again if the kernel's source changed while it compiled
        warm = subprocess.run([excavator, 'offline', '--warm'], stdout=subprocess.PIPE,
                              text=True, env=env, cwd=ROOT)
        if warm.returncode == 0:
            break
    warm.check_returncode()
    print(warm.stdout.strip())
    warm_out = ('compiled' if 'compiled into' in warm.stdout else 'loaded from the cache') + \
        re.sub(r'^.* in ([0-9.]+ s);.*$', r' in \1', warm.stdout.strip())
    cmds = {'auto': pkg_cmd + ['--kernel', 'compiled'],
            'interpreted': pkg_cmd + ['--kernel', 'interpreted'],
            'numpy': np_cmd}
    if a.baseline is not None:
        base = a.baseline.resolve()
        subprocess.run([sys.executable, '-m', 'compileall', '-q', str(base)], check=True)
        base_cli = ['env', f'PYTHONPATH={base}', sys.executable, '-c',
                    'from excavator_control.tools.cli import console; console()']
        # the same command as the first row, its kernel's cache warmed like ours
        subprocess.run(base_cli + ['offline', '--warm'], check=True, env=env, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        cmds['baseline'] = base_cli + cmds['auto'][1:]
    runs = _time_rounds(cmds, a.repeat, env)
    (all_auto, out_auto), (all_int, out_int), (all_np, _) = (
        runs['auto'], runs['interpreted'], runs['numpy'])
    t_auto, t_int, t_np = (statistics.median(x) for x in (all_auto, all_int, all_np))
    cpu = {k: statistics.median(v) for k, v in CPU_OF.items()}
    k_auto, sim_auto, load_auto = _simulated(out_auto)
    k_int, sim_int, _ = _simulated(out_int)
    s_auto, s_int, ld_auto = (statistics.median(x) for x in (sim_auto, sim_int, load_auto))
    print(f'excavator offline, --kernel compiled ({k_auto}): median {t_auto:.3f} s '
          f'[{_fmt(all_auto)}]; simulation inside {s_auto:.3f} s, kernel load {ld_auto:.3f} s')
    print(f'excavator offline, kernel interpreted: median {t_int:.3f} s [{_fmt(all_int)}]; '
          f'simulation inside {s_int:.3f} s')
    print(f'plain numpy per step (whole command): median {t_np:.3f} s [{_fmt(all_np)}]')
    if a.baseline is not None:
        print(f'baseline ({a.baseline_label or a.baseline}), the same command: median '
              f'{statistics.median(runs["baseline"][0]):.3f} s [{_fmt(runs["baseline"][0])}]')
    print('CPU seconds, median: ' + ', '.join(f'{k} {v:.3f}' for k, v in cpu.items()))
    # the two implementations compute the same run
    from excavator_control.sim import offline
    from excavator_control.core.params import load_preset
    with tempfile.TemporaryDirectory() as tmp:
        numpy_run(Path(tmp))
        q_np = np.load(Path(tmp) / 'numpy_run.npz')['q']
    cfg = load_preset('paper_smc')
    log, _ = offline.simulate(cfg)
    agree = float(np.max(np.abs(q_np - log.q)))
    print(f'max |q_numpy - q_package| = {agree:.3g} rad')
    # where the time goes: start-up alone, the run without the bag, the loops in-process
    t_imp, _ = _time([sys.executable, '-c', STARTUP], a.repeat, env)
    t_nobag, _ = _time(pkg_cmd[:-2] + ['--no-bag'], a.repeat, env)
    offline.load_compiled()
    from excavator_control.sim.offline import simulate_log
    loop_int, loop_c, loop_np = [], [], []
    for _ in range(3):
        t0 = time.perf_counter()
        offline.simulate(cfg)
        loop_int.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        log_c, _ = simulate_log(cfg)
        loop_c.append(time.perf_counter() - t0)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            numpy_run(Path(tmp))
            loop_np.append(time.perf_counter() - t0)
    l_int, l_c, l_np = (statistics.median(x) for x in (loop_int, loop_c, loop_np))
    same_c = bool(np.array_equal(log_c.q, log.q))
    print(f'start-up (imports) {t_imp:.3f} s; excavator offline --no-bag {t_nobag:.3f} s; '
          f'in-process plan+simulate: interpreted {l_int:.3f} s, compiled {l_c:.3f} s '
          f'(bit-identical: {same_c}), numpy {l_np:.3f} s')
    # floors: the libraries a bag needs (numpy, rosbags' writer and the Jazzy type store),
    # imported by a bare interpreter; and writing this run's bag in-process
    t_libs, _ = _time([sys.executable, '-c', LIBS_IMPORT], a.repeat, env)
    t_blas = (_time([sys.executable, '-c', BLAS_IMPORT[0]], a.repeat, env)[0]
              - _time([sys.executable, '-c', BLAS_IMPORT[1]], a.repeat, env)[0])
    print(f'scipy.linalg import (what the BLAS preload avoids) {t_blas:.3f} s')
    plan_ = offline.build_plan(cfg)
    log, _ = offline.simulate(cfg, plan_)
    bag_t = []
    for _ in range(3):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            offline.write_bag(Path(tmp) / 'bag', cfg, log, plan_)
            bag_t.append(time.perf_counter() - t0)
    t_bag = statistics.median(bag_t)
    ratio_auto, ratio_int = l_np / s_auto, l_np / s_int
    whole_ok, sim_ok = t_auto <= WHOLE_TARGET, ratio_auto >= SIM_TARGET
    speedup = t_np / t_auto

    def met(ok: bool) -> str:
        return 'met' if ok else 'not met'
    print(f'whole command, --kernel compiled: {t_auto:.3f} s (target <= {WHOLE_TARGET} s: '
          f'{met(whole_ok)}); its simulation {ratio_auto:.0f}x the plain numpy loop (target '
          f'>= {SIM_TARGET:.0f}x: {met(sim_ok)}); interpreted: {t_int:.3f} s, {ratio_int:.1f}x')
    cmd = 'python bench/bench_offline.py' + ''.join(
        f' {x}' for x in (argv if argv is not None else sys.argv[1:]))
    body = '\n'.join([
        '## Offline run as a whole command (`bench/bench_offline.py`)', '',
        f'`{cmd.strip()}` — paper_smc (6 s dig + 1 s hold, 7001 states at 1 ms), '
        f'subprocess start to exit, the three commands interleaved round by round, median of '
        f'{a.repeat}; before them the package byte-compiled and the compiled kernel\'s cache '
        f'warmed (`excavator offline --warm`: {warm_out}).', '',
        '| command | median [s] | runs [s] | CPU, median [s] |', '|---|---:|---|---:|',
        f'| `excavator offline --preset paper_smc --out TMP` (plan, simulate, MCAP bag; '
        f'`--kernel compiled` on the warm cache: the {k_auto} kernel) | **{t_auto:.3f}** | '
        f'{_fmt(all_auto)} | {cpu["auto"]:.3f} |',
        f'| the same with `--kernel interpreted` (no numba imported) | {t_int:.3f} | '
        f'{_fmt(all_int)} | {cpu["interpreted"]:.3f} |',
        f'| plain numpy per step (`--numpy-run TMP`: np.array D/C/G, np.linalg.solve, RK4 on '
        f'arrays; writes an .npz, no bag) | {t_np:.3f} | {_fmt(all_np)} | '
        f'{cpu["numpy"]:.3f} |',
        *([f'| the same command of the package at {a.baseline_label or a.baseline} (baseline, '
           f'same rounds) | {statistics.median(runs["baseline"][0]):.3f} | '
           f'{_fmt(runs["baseline"][0])} | {cpu["baseline"]:.3f} |']
          if a.baseline is not None else []),
        f'| inside `excavator offline` ({k_auto}): plan + simulate, as it prints it | '
        f'{s_auto:.3f} | {_fmt(sim_auto)} | |',
        f'| inside `excavator offline` ({k_auto}): importing numba and loading the '
        f'kernel\'s machine code from the cache | {ld_auto:.3f} | {_fmt(load_auto)} | |',
        f'| inside `excavator offline --kernel interpreted`: plan + simulate | {s_int:.3f} | '
        f'{_fmt(sim_int)} | |',
        f'| `python -c "{STARTUP}"` (start-up alone) | {t_imp:.3f} | | |',
        f'| `excavator offline --preset paper_smc --no-bag` (auto) | {t_nobag:.3f} | | |',
        f'| in-process plan + simulate, median of 3: interpreted / compiled '
        f'(`offline.simulate_log`'
        f', the same run bit for bit: {same_c}) / plain numpy | {l_int:.3f} / {l_c:.3f} / '
        f'{l_np:.3f} | | |',
        f'| floor: `python -c "{LIBS_IMPORT}"` (the libraries a bag needs, nothing of ours) | '
        f'{t_libs:.3f} | | |',
        f'| what `offline._preload_blas` saves the compiled command: `python -c '
        f'"{BLAS_IMPORT[0]}"` minus `python -c "{BLAS_IMPORT[1]}"` | {t_blas:.3f} | | |',
        f'| floor: writing this run\'s bag in-process (`offline.write_bag`, median of 3) | '
        f'{t_bag:.3f} | | |',
        '', f'Both compute the same run: max |θ_numpy − θ_package| = {agree:.2g} rad.', '',
        f'Targets: the whole command with `--kernel compiled` on a warm cache '
        f'**{t_auto:.3f} s** (target: no slower than 1.1–1.3 s, median ≤ {WHOLE_TARGET} s: '
        f'{met(whole_ok)}); the simulation inside it against the plain numpy loop timed in '
        f'this run (in-process, {l_np:.3f} s): **{ratio_auto:.0f}×** (target ≥ '
        f'{SIM_TARGET:.0f}×: {met(sim_ok)}). Both: {met(whole_ok and sim_ok)}. Its CPU time '
        f'(user + system, median) {cpu["auto"]:.3f} s. With '
        f'`--kernel interpreted` (what `auto` runs for these 7001 states): {t_int:.3f} s '
        f'whole, {ratio_int:.1f}× '
        f'({met(t_int <= WHOLE_TARGET)} / {met(ratio_int >= SIM_TARGET)}).',
        *([f'Against the baseline in the same rounds: compiled {t_auto:.3f} s vs '
           f'{statistics.median(runs["baseline"][0]):.3f} s '
           f'({"no slower" if t_auto <= statistics.median(runs["baseline"][0]) else "slower"}),'
           f' interpreted {t_int:.3f} s.'] if a.baseline is not None else []),
        f'Whole command against the whole numpy command: {speedup:.1f}× (target ≥ 8×: '
        f'{met(speedup >= 8)}); a bare interpreter importing numpy, rosbags\' writer and its '
        f'type store takes {t_libs:.3f} s of the {t_auto:.3f} s.',
        '', info + f'; {time.strftime("%Y-%m-%d")}.'])
    if not a.no_write:
        write_section(MARK, body, a.out)
        print(f'written to {a.out} (section {MARK})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
