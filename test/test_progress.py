"""The launcher's progress: a bar only on a terminal, a plain line every few seconds in logs."""
from __future__ import annotations

from excavator_control.tools.launcher import Progress


def test_progress_in_a_log_is_a_line_every_few_seconds(monkeypatch):
    import excavator_control.tools.launcher as launcher
    clock = [100.0]
    monkeypatch.setattr(launcher.time, 'monotonic', lambda: clock[0])
    lines: list[str] = []
    p = Progress(7.0, 'paper_smc lockstep', lines.append, every=5.0, tty=False)
    for k in range(1, 701):                   # 700 updates over 14 s of wall time
        clock[0] = 100.0 + 0.02 * k
        p.update(0.01 * k)
    p.close()
    assert lines == ['paper_smc lockstep: 2.50/7.00 s sim (36 %), 5.0 s',
                     'paper_smc lockstep: 5.00/7.00 s sim (71 %), 10.0 s',
                     'paper_smc lockstep: 7.00/7.00 s sim (100 %), 14.0 s']
    assert not any('\r' in line for line in lines)


def test_progress_on_a_terminal_is_a_bar(capsys):
    p = Progress(2.0, 'run', print, tty=True)
    p.update(1.0)
    p.update(2.0)
    p.close()
    err = capsys.readouterr().err
    assert '\r' in err and '2.00/2.00 s sim' in err
