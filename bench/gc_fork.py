"""Benchmark: what a full garbage collection costs a role forked from the launcher, with and
without the launcher's heap frozen (deploy.roles.freeze_startup_heap, gc.freeze).

The launcher imports what the roles need (deploy.prefork.WARM_MODULES: numpy, zenoh, MuJoCo,
Pinocchio, the roles' modules, ~100 000 objects the collector tracks) and forks one child per
role. A full collection in a child walks every tracked object and writes to its header: the
first one copies the inherited heap page by page (copy-on-write) on top of the walk, and the
role, its heartbeat thread included (they share the GIL), stalls meanwhile. Frozen, the
inherited objects are never walked. Each figure: one fork, the first and second full
collection in the child (wall time, ms), median over --rounds forks. Figures are of this
machine on this day (the date is printed).

Usage: .venv/bin/python bench/gc_fork.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import datetime
import gc
import importlib
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # no BLAS thread pool to fork across

from deploy.prefork import WARM_MODULES  # noqa: E402
from deploy.roles import freeze_startup_heap  # noqa: E402


def one_fork(freeze: bool) -> tuple[float, float]:
    """(first, second) full collection in a freshly forked child, ms."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        if freeze:
            freeze_startup_heap()
        t0 = time.perf_counter()
        gc.collect()
        t1 = time.perf_counter()
        gc.collect()
        t2 = time.perf_counter()
        os.write(write_end, f"{(t1 - t0) * 1e3} {(t2 - t1) * 1e3}".encode())
        os._exit(0)
    os.close(write_end)
    first, second = map(float, os.read(read_end, 100).split())
    os.close(read_end)
    os.waitpid(pid, 0)
    return first, second


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=5, help="forks per figure; the median is shown (default 5)")
    args = p.parse_args(argv)
    for module in WARM_MODULES:
        importlib.import_module(module)
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    tracked = len(gc.get_objects())
    print(f"a full collection in a role forked from the launcher; {when}; {tracked} objects tracked")
    print("| launcher's heap | first full collection (ms) | second (ms) |\n| --- | ---: | ---: |")
    for freeze in (False, True):
        runs = [one_fork(freeze) for _ in range(args.rounds)]
        first = statistics.median(r[0] for r in runs)
        second = statistics.median(r[1] for r in runs)
        print(f"| {'frozen' if freeze else 'as inherited'} | {first:.1f} | {second:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
