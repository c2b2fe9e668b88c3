"""Warm refit (smoothing and inverse forces reused) against a cold fit, and a cold ``cilia fit``.

Run: .venv/bin/python benchmarks/bench_refit.py [--repeat 5]   (prints markdown tables)

The trace: N = 20, 3 beats of 100 frames (300 frames), the sample beat re-sampled from
its own smooth fit plus 0.5° noise, with no period stated (so it is estimated, as for
most angle tables). Each warm refit changes one of b, C, L or the law, as a student
dragging the app's sliders does; the cold fit runs the same settings with ``cache=None``.
The cold CLI time is the wall time of ``cilia fit sample_data/ciliary_beat.csv`` in a
fresh subprocess, import included (the console script, and alternately ``cli.main`` called
without its garbage-collector freeze); a second table splits such a fresh run into the import
of ``cilia_core.cli`` (numpy, scipy.linalg and scipy.optimize, numba: the diagnosis, pandas
and scipy.signal/stats are no longer imported by a fit), the first numba call (loading the
compiled kernels from numba's on-disk cache) and the rest of the fit. One BLAS thread, as
in bench_fit.py.

Both wall and CPU time are printed: on a machine shared with other jobs the wall time
grows with the load, and so, less, does the CPU time (shared caches and cores); the
minimum over all refits is printed too, as the least disturbed run.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from cilia_core import StageCache, fit, load_trace, make_trace  # noqa: E402
from cilia_core.chain import resample_chain  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data" / "ciliary_beat.csv"

#: One change per refit, cycled: (label, fit keywords). L stays 50 except in the L rows.
CHANGES = [
    ("b", dict(damping=4000.0)), ("b", dict(damping=6000.0)), ("b", dict(damping=5000.0)),
    ("C", dict(stiffness_max=3.0e4)), ("C", dict(stiffness_max=np.inf)),
    ("L", dict(n_intervals=45)), ("L", dict(n_intervals=50)),
    ("law", dict(control="smooth")), ("law", dict(control="free")),
]


def make_bench_trace():
    src = load_trace(SAMPLE, n_rods=20)
    warm = fit(src, n_intervals=50, cache=None)
    ph = np.arange(300) / 100.0
    phi = resample_chain(warm.smooth(ph % 1.0), 20)
    rng = np.random.default_rng(0)
    return make_trace(ph * warm.period, phi + np.deg2rad(0.5) * rng.standard_normal(phi.shape))


def refits(trace, repeat: int):
    """Per change: warm (shared cache) and cold (no cache) (wall, CPU) times; warm stage timings."""
    cache = StageCache()
    base = dict(n_intervals=50)
    fit(trace, cache=cache, **base)  # the first fit of this trace fills the cache
    warm: dict[str, list[tuple[float, float]]] = {}
    cold: dict[str, list[tuple[float, float]]] = {}
    stages: dict[str, list[float]] = {}
    kw = dict(base)
    for _ in range(repeat):
        for label, change in CHANGES:
            kw.update(change)
            t0, c0 = time.perf_counter(), time.process_time()
            res = fit(trace, cache=cache, **kw)
            warm.setdefault(label, []).append((time.perf_counter() - t0, time.process_time() - c0))
            for k, v in res.timings.items():
                stages.setdefault(k, []).append(v)
            t0, c0 = time.perf_counter(), time.process_time()
            fit(trace, cache=None, **kw)
            cold.setdefault(label, []).append((time.perf_counter() - t0, time.process_time() - c0))
    return warm, cold, stages, cache


def cold_cli(runs: int) -> dict[str, list[tuple[float, float]]]:
    """(wall, CPU) of fresh ``cilia fit`` runs: the console script (``cli.run``, the collector
    frozen after the import and before the exit) and, alternately, ``cli.main`` called the
    plain way (``sys.exit(main())``, the script before that change)."""
    exe = Path(sys.executable).with_name("cilia")
    cmds = {"cilia (cli.run)": [str(exe), "fit", str(SAMPLE)] if exe.exists() else [
                sys.executable, "-m", "cilia_core.cli", "fit", str(SAMPLE)],
            "sys.exit(cli.main())": [sys.executable, "-c",
                                     "import sys\nfrom cilia_core.cli import main\nsys.exit(main())",
                                     "fit", str(SAMPLE)]}
    out: dict[str, list[tuple[float, float]]] = {k: [] for k in cmds}
    for k in range(runs):
        for label in (list(cmds) if k % 2 == 0 else list(cmds)[::-1]):
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmds[label], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           check=False)
            wall = time.perf_counter() - t0
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            out[label].append((wall, r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime))
    return out


_SPLIT = r"""
import io, sys, time
from contextlib import redirect_stdout
t0, c0 = time.perf_counter(), time.process_time()
from cilia_core import cli
from cilia_core._pava import pava_bounded
import numpy as np
t1, c1 = time.perf_counter(), time.process_time()
pava_bounded(np.ones(3), np.ones(3), np.ones(3), np.zeros(3), np.ones(3), -1.0, 1.0, np.inf)
t2, c2 = time.perf_counter(), time.process_time()
with redirect_stdout(io.StringIO()):
    cli.main(["fit", sys.argv[1]])
t3, c3 = time.perf_counter(), time.process_time()
print(t1 - t0, c1 - c0, t2 - t1, c2 - c1, t3 - t2, c3 - c2)
"""


def cold_split(runs: int) -> list[list[float]]:
    """(wall, CPU) of import, first numba call and the fit, each run in a fresh process."""
    out = []
    for _ in range(runs):
        r = subprocess.run([sys.executable, "-c", _SPLIT, str(SAMPLE)], cwd=ROOT, capture_output=True,
                           text=True, check=True)
        out.append([float(x) for x in r.stdout.split()])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="cycles through the changes")
    ap.add_argument("--cli-runs", type=int, default=3)
    args = ap.parse_args()
    trace = make_bench_trace()
    warm, cold, stages, cache = refits(trace, args.repeat)
    ms = lambda v: f"{1000 * statistics.median(v):.1f}"  # noqa: E731

    def cols(v):
        return f"{ms([w for w, _ in v])} | {ms([c for _, c in v])}"

    print(f"## refit, N = 20, L = 50, 3 beats of 100 frames ({args.repeat} cycles of "
          f"{len(CHANGES)} changes; median ms; load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores)\n")
    print("| change | warm wall | warm CPU | cold wall | cold CPU |\n|---|---|---|---|---|")
    for label in warm:
        print(f"| {label} | {cols(warm[label])} | {cols(cold[label])} |")
    all_w = [x for v in warm.values() for x in v]
    all_c = [x for v in cold.values() for x in v]
    print(f"| **all** | {cols(all_w)} | {cols(all_c)} |\n")
    lo = lambda v: f"{1000 * min(v):.1f}"  # noqa: E731  (the least disturbed run, on a shared machine)
    print(f"minimum over all changes (ms): warm wall {lo([w for w, _ in all_w])}, warm CPU "
          f"{lo([c for _, c in all_w])}; cold wall {lo([w for w, _ in all_c])}, cold CPU {lo([c for _, c in all_c])}\n")
    print("warm refit stages (median ms): "
          + ", ".join(f"{k} {ms(v)}" for k, v in stages.items()))
    print(f"cache: {len(cache)} entries, {cache.nbytes / 2**20:.2f} MiB; hits {dict(cache.hits)}, "
          f"misses {dict(cache.misses)}\n")
    cli = cold_cli(args.cli_runs)
    print("## cold `cilia fit sample_data/ciliary_beat.csv` (fresh process, import included)\n")
    print("| entry | runs | median wall s | min wall s | median CPU s |\n|---|---|---|---|---|")
    for label, v in cli.items():
        walls, cpus = [w for w, _ in v], [c for _, c in v]
        print(f"| {label} | {len(v)} | {statistics.median(walls):.2f} | {min(walls):.2f} | "
              f"{statistics.median(cpus):.2f} |")
    split = cold_split(args.cli_runs)
    print("\n| part (median of fresh runs) | wall s | CPU s |\n|---|---|---|")
    for k, label in enumerate(("import cilia_core.cli", "first numba call (cache load)", "load + fit + print")):
        print(f"| {label} | {statistics.median(r[2 * k] for r in split):.2f} | "
              f"{statistics.median(r[2 * k + 1] for r in split):.2f} |")


if __name__ == "__main__":
    main()
