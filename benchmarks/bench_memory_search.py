"""One effect's θ search (``trajectory.fit_effect``) at N = 20, timed with the forward path chosen.

The diagnosis scores each candidate effect by a θ search in which every evaluation
identifies the control and forward-simulates the held-out beats. Viscoelastic memory
carries a state per hinge; ``--forward radau`` runs its forward simulations as they ran
before the compiled kernel carried that state (scipy's Radau with the analytic Jacobian,
same tolerances), ``--forward bdf3`` as ``fold_residual`` asks (the compiled BDF3 kernel).
Every forward run's ``method`` is counted, so the output says what really ran.

The beat is the paper-law null of ``bench_diagnose.py`` (3 beats × 100 frames, 0.1° noise,
draw 0), cached in ``benchmarks/out``.

Run: ``python benchmarks/bench_memory_search.py [--rods 20] [--forward both] [--effect viscoelastic_memory]``;
``--ranking`` times one whole ``--fast`` ranking of the same beat instead.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import time
from pathlib import Path

import numpy as np

from cilia_core import trajectory
from cilia_core._kernels import warm_up
from cilia_core.diagnose import beat_index
from cilia_core.effects import make_effect
from cilia_core.smoothing import fold_phase
from cilia_core.trajectory import LawSpec, fit_effect, force_space_start, make_folds

OUT = Path(__file__).resolve().parent / "out"


def null_trace(n_rods: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Time, noisy angles and period of the paper-law null beat (cached)."""
    path = OUT / f"memory_search_null_{n_rods}.npz"
    if path.exists():
        d = np.load(path)
        return d["time"], d["phi"], float(d["period"])
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_diagnose import clean_beats

    clean = clean_beats("paper", "none", n_rods)[100]
    rng = np.random.default_rng(1000)
    phi = clean.phi_clean + np.deg2rad(0.1) * rng.standard_normal(clean.phi_clean.shape)
    OUT.mkdir(exist_ok=True)
    np.savez(path, time=clean.trace.time, phi=phi, period=clean.trace.period)
    return clean.trace.time, phi, float(clean.trace.period)


def _forward_as(forward: str, real, methods: collections.Counter):
    """``trajectory.simulate`` that, for "radau", runs models with a state (memory) by
    scipy's Radau, as before the kernel carried it, and counts the methods that ran."""

    def counted(*args, **kw):
        if forward == "radau" and any(getattr(x, "n_aux", 0) for x in kw.get("extras", ())):
            kw["method"] = "Radau"
        res = real(*args, **kw)
        methods[res.method] += 1
        return res

    return counted


def ranking(tt, phi, period, forward: str, jobs: int) -> None:
    """One ``--fast`` ranking of every effect (``diagnose`` defaults), with its timings.

    The workers are forked, so they inherit the patched forward path (their method counts
    stay in the workers and are not shown).
    """
    from cilia_core.diagnose import diagnose
    from cilia_core.trace import make_trace

    real = trajectory.simulate
    trajectory.simulate = _forward_as(forward, real, collections.Counter())
    try:
        t0 = time.perf_counter()
        d = diagnose(make_trace(tt, phi, period=period, source="paper-none-100-0"), n_jobs=jobs,
                     simulate_angles=False)
        secs = time.perf_counter() - t0
    finally:
        trajectory.simulate = real
    effs = [s for s in d.ranking if s.kind == "effect"]
    print(f"ranking ({forward}): {secs:.1f} s, law {d.control['label']}, top {effs[0].effect}, "
          f"significant {[s.effect for s in effs if s.significant] or '-'}; load average {os.getloadavg()[0]:.1f}")
    for k, v in sorted(d.timings.items(), key=lambda kv: -kv[1]):
        print(f"  {k:55s} {v:6.1f} s")


def search(folds, spec: LawSpec, effect_name: str, forward: str, max_nfev: int) -> dict:
    """One θ search; ``forward`` "radau" forces scipy's Radau in every forward run."""
    effect = make_effect(effect_name)
    methods: collections.Counter[str] = collections.Counter()
    real = trajectory.simulate

    trajectory.simulate = _forward_as(forward, real, methods)
    try:
        start = force_space_start(folds[0], spec, effect)
        t0 = time.perf_counter()
        ef = fit_effect(folds, spec, effect, start=start, max_nfev=max_nfev)
        secs = time.perf_counter() - t0
    finally:
        trajectory.simulate = real
    return dict(forward=forward, seconds=secs, nfev=ef.nfev, theta=ef.theta,
                rss=float(np.sum(ef.residual**2)), failed=ef.failed_runs, methods=dict(methods))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rods", type=int, default=20)
    ap.add_argument("--effect", default="viscoelastic_memory")
    ap.add_argument("--law", default="free:10", help="law:size of the θ search (default: %(default)s)")
    ap.add_argument("--forward", choices=["radau", "bdf3", "both"], default="both")
    ap.add_argument("--max-nfev", type=int, default=12)
    ap.add_argument("--ranking", action="store_true",
                    help="instead of one θ search, one whole --fast ranking (diagnose's defaults)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes of --ranking")
    args = ap.parse_args()
    law, size = args.law.split(":")
    spec = LawSpec(law, int(size))
    warm_up()
    tt, phi, period = null_trace(args.rods)
    phase = fold_phase(tt, period)
    idx, complete = beat_index(tt, period)
    folds = make_folds(phase, phi, idx, complete, damping=5000.0)[0]
    print(f"# N = {args.rods}, {phi.shape[0]} frames, {len(folds)} folds, law {spec.label}, "
          f"effect {args.effect}, load average {os.getloadavg()[0]:.1f}", flush=True)
    runs = ["radau", "bdf3"] if args.forward == "both" else [args.forward]
    if args.ranking:
        for fw in runs:
            ranking(tt, phi, period, fw, args.jobs)
        return
    out = []
    for fw in runs:
        r = search(folds, spec, args.effect, fw, args.max_nfev)
        out.append(r)
        theta = np.array2string(r["theta"], precision=5)
        print(f"{fw:6s} {r['seconds']:6.1f} s  {r['nfev']:3d} evaluations  θ = {theta}"
              f"  RSS {r['rss']:.6g}  failed runs {r['failed']}  methods {r['methods']}", flush=True)
    if len(out) == 2:
        a, b = out
        rel = np.abs(a["theta"] - b["theta"]) / np.maximum(np.abs(a["theta"]), 1e-300)
        print(f"speed-up {a['seconds'] / b['seconds']:.1f}×; θ differs by {np.max(rel):.2e} (relative), "
              f"RSS by {abs(a['rss'] - b['rss']) / a['rss']:.2e}; load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
