"""What each chunk compression costs the recorder's bag writer and what it saves.

    .venv/bin/python bench/bench_compression.py BAG [--repeat 3]

Reads every message of the recorded bag ``BAG`` into memory, then writes them, per
compression (none, zstd, lz4), as the recorder does: through ``SplitBagWriter`` in splits
of 1 s of log time (``wall_clock`` fixed: no split by wall time). Prints per compression
the bag's bytes, bytes per second of log time, the ratio to none and the writer's CPU time
(``time.process_time``, median of ``--repeat``; the recorder's other work, DDS and the CDR
check, is not in it). docs/RECORDER.md quotes it.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from excavator_control.core.interfaces import COMPRESSIONS  # noqa: E402
from excavator_control.messages import bagio  # noqa: E402
from excavator_control.messages.bagtools import SplitBagWriter  # noqa: E402


def write_as_recorder(out: Path, topics: dict[str, str], messages, compression: str) -> None:
    """``messages`` (topic, log time, CDR), in order, written as the recorder writes them:
    :class:`SplitBagWriter`, splits of 1 s of log time (no split by wall time)."""
    with SplitBagWriter(out, topics=topics, split_duration=1.0, wall_clock=lambda: 0.0,
                        compression=compression) as w:
        for topic, t, data in messages:
            w.write_raw(topic, t, data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('bag', type=Path)
    ap.add_argument('--repeat', type=int, default=3)
    args = ap.parse_args(argv)
    from rosbags.highlevel import AnyReader
    with AnyReader([args.bag], default_typestore=bagio.TYPESTORE) as r:
        topics = {c.topic: c.msgtype for c in r.connections}
        msgs = [(c.topic, t, bytes(d)) for c, t, d in r.messages()]
    span = (msgs[-1][1] - msgs[0][1]) / 1e9
    print(f'{args.bag}: {len(msgs)} messages, {span:.3f} s of log time')
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for c in COMPRESSIONS:
            cpu = []
            for i in range(args.repeat):
                out = Path(tmp) / f'{c}{i}'
                t0 = time.process_time()
                write_as_recorder(out, topics, msgs, c)
                cpu.append(time.process_time() - t0)
                sizes[c] = sum(p.stat().st_size for p in out.iterdir() if p.is_file())
                shutil.rmtree(out)
            print(f'{c:5s} {sizes[c]:>10d} B  {sizes[c] / span / 1e3:7.1f} kB/s  '
                  f'{sizes["none"] / sizes[c]:4.2f}x  writer CPU {statistics.median(cpu):.3f} s '
                  f'({", ".join(f"{x:.3f}" for x in cpu)})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
