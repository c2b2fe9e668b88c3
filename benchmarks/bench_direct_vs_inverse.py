"""The paper's claim, measured: identification by inverse dynamics against the direct approach.

Run: .venv/bin/python benchmarks/bench_direct_vs_inverse.py [--cap 30] [--cases 10x10,20x50]
(prints markdown tables; nothing is asserted; one core, about 4 × cap with the default cases)

Both run in this process on the same synthetic beat (travelling-bend control, 100 frames,
0.3° noise; N = 10 and 20, L = 10 and 50). Beats are generated once and cached in
``benchmarks/out/beats/``.

* **Inverse**: :func:`cilia_core.fit` (smoothing → inverse dynamics → exact identification
  → verification). Its K is the verified ∫(φ − φ̃)² dt, averaged over rods.
* **Direct**: ``scipy.optimize.least_squares`` (trf) over the same 2NL unknowns (c, ψ⁰)
  and the same feasible set: c ≥ 0 and non-decreasing from each rod's reset interval
  (written as c = cumulative sums of u ≥ 0, so the chain of eq. 7 is a box constraint) and
  the ψ⁰ bounds of eq. 8. It sets its **own** resets, at the interval holding each rod's
  smoothed ψ̃_i peak (not the inverse fit's). Each residual is a forward simulation
  (:func:`cilia_core.simulate`, the compiled BDF3 at rtol 1e-7) compared with the same
  smoothed angles φ̃ on the same grid, from the same initial state, so its objective ‖r‖²
  *is* K_mean. Its Jacobian is as cheap as we could make it without a sensitivity solver:
  forward differences in each interval's (c, ψ⁰), each simulated only from the stored
  state at that interval's start (the control cannot act earlier), and the exact chain
  rule through the cumulative sums. It starts from the one guess that needs no
  identification: c = 10·b on every interval and ψ⁰ = the interval mean of ψ̃. It is
  stopped at ``--cap`` CPU seconds (or ``--wall-cap`` wall seconds, whichever comes
  first); the best K seen at any evaluation counts. CPU time is used throughout because
  the machine is shared.

The speed ratio at equal K is (direct time to first reach K ≤ K_inverse) / (the whole
inverse fit's time: smoothing, inverse dynamics, identification and verification); when the
direct run never reaches it, the ratio is at least its run time / the inverse fit's time.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import cilia_core.pipeline as _pipeline  # noqa: E402
from cilia_core import fit, make_trace, simulate  # noqa: E402
from cilia_core.chain import to_relative  # noqa: E402
from cilia_core.forward import Control  # noqa: E402
from cilia_core.identify import psi0_bounds  # noqa: E402
from cilia_core.synthetic import generate_beat, travelling_bend_control  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"
clock = time.process_time  # CPU seconds of this process: stable on a shared machine (all one-threaded)


class _CpuClock:
    """Stands in for ``time`` in the pipeline, so its stage timers read CPU time too."""

    perf_counter = staticmethod(clock)

    def __getattr__(self, name: str):
        return getattr(time, name)


_pipeline.time = _CpuClock()  # type: ignore[assignment]
DAMPING = 5000.0
CASES = ((10, 10), (10, 50), (20, 10), (20, 50))


def beat_trace(n: int, l_int: int, *, frames: int = 100, noise_deg: float = 0.3):
    """A periodic travelling-bend beat at (N, L), cached as .npz (generation takes ~10-60 s)."""
    path = OUT / "beats" / f"travelling_N{n}_L{l_int}_F{frames}_noise{noise_deg:g}.npz"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        b = generate_beat(travelling_bend_control(n, l_int), damping=DAMPING, frames_per_beat=frames,
                          noise_deg=noise_deg, seed=1)
        np.savez(path, time=b.trace.time, phi=b.trace.phi, period=b.trace.period)
    z = np.load(path)
    return make_trace(z["time"], z["phi"], period=float(z["period"]), source=path.name)


class _Cap(Exception):
    pass


@dataclass
class DirectRun:
    """What the direct optimiser reached, and when."""

    k_start: float
    k_best: float = np.inf
    n_sims: int = 0
    n_fail: int = 0
    wall: float = 0.0
    cpu: float = 0.0
    sim_time: float = 0.0
    stopped: str = ""
    history: list[tuple[float, float]] = field(default_factory=list)  # (CPU s, best K so far)

    def time_to(self, k: float) -> float | None:
        for t, kb in self.history:
            if kb <= k:
                return t
        return None


def direct_resets(res) -> np.ndarray:
    """The direct approach's own reset rule: the interval holding each rod's smoothed ψ̃_i peak.

    Computed from the smoothed angles alone (the data any direct fit starts from), not
    taken from the inverse fit's identification.
    """
    psi = to_relative(res.phi_smooth)
    m = res.t.size // res.n_intervals
    return np.argmax(psi, axis=0) // m


def direct_fit(res, *, cap: float, wall_cap: float, rtol: float = 1e-7, atol: float = 1e-9) -> DirectRun:
    """least_squares over (u, ψ⁰), each residual a forward simulation against φ̃ (see module doc).

    The Jacobian uses causality: c and ψ⁰ of interval l only change the motion from l on,
    so each of its 2N columns is one forward difference simulated from the stored state at
    l/L to the end of the cycle (half a cycle on average: a Jacobian costs about NL
    whole-cycle simulations instead of 2NL), and dc/du (the cumulative sums of the
    monotone chain) is applied exactly.
    """
    n, l_int = res.n_rods, res.n_intervals
    t, target = res.t, res.phi_smooth
    phi0, dphi0 = res.smooth(np.array([0.0]), 0)[0], res.smooth(np.array([0.0]), 1)[0]
    c_scale = 10.0 * DAMPING
    resets = direct_resets(res)
    orders = [np.roll(np.arange(l_int), -int(resets[i])) for i in range(n)]
    lo_psi, hi_psi = psi0_bounds(n)
    m = t.size // l_int
    psi_mean = to_relative(target).reshape(l_int, m, n).mean(axis=1)  # (L, N)
    norm = 1.0 / np.sqrt(target.size)
    edges = np.arange(l_int) / l_int
    t_all = np.union1d(t, edges)
    at_edge, at_t = np.searchsorted(t_all, edges), np.searchsorted(t_all, t)
    # dc/du: c[order[k], i] = c_scale · Σ_{j ≤ k} u[i, j]
    dcdu = np.zeros((n, l_int, l_int))
    for i in range(n):
        for k in range(l_int):
            dcdu[i, orders[i][k], : k + 1] = c_scale

    def unpack(x: np.ndarray) -> Control:
        u = x[: n * l_int].reshape(n, l_int)
        c = np.empty((l_int, n))
        for i in range(n):
            c[orders[i], i] = np.cumsum(u[i]) * c_scale
        return Control(c=c, psi0=x[n * l_int :].reshape(l_int, n))

    x0 = np.concatenate([np.tile(np.r_[1.0, np.zeros(l_int - 1)], n), psi_mean.ravel()])
    x0[n * l_int :] = np.clip(x0[n * l_int :], np.tile(lo_psi, l_int) + 1e-9, np.tile(hi_psi, l_int) - 1e-9)
    lb = np.concatenate([np.zeros(n * l_int), np.tile(lo_psi, l_int)])
    ub = np.concatenate([np.full(n * l_int, np.inf), np.tile(hi_psi, l_int)])
    run = DirectRun(k_start=np.nan)
    t_start, w_start = clock(), time.perf_counter()
    cache: dict[str, np.ndarray] = {}

    def check_cap() -> None:
        if clock() - t_start > cap or time.perf_counter() - w_start > wall_cap:
            raise _Cap

    def sim(ctl: Control, y0: np.ndarray, a: float, te: np.ndarray):
        ts = clock()
        fw = simulate(ctl, damping=DAMPING, phi0=y0[:n], dphi0=y0[n:], t_span=(a, 1.0), t_eval=te,
                      rtol=rtol, atol=atol)
        run.sim_time += clock() - ts
        run.n_sims += 1
        return fw

    def resid(x: np.ndarray) -> np.ndarray:
        check_cap()
        fw = sim(unpack(x), np.r_[phi0, dphi0], 0.0, t_all)
        if not fw.success or not np.all(np.isfinite(fw.phi)):
            run.n_fail += 1
            r = np.full(target.size, 10.0 * norm)
            cache.clear()
        else:
            r = (fw.phi[at_t] - target).ravel() * norm
            cache.update(x=x.copy(), states=np.hstack([fw.phi, fw.dphi])[at_edge], phi=fw.phi[at_t])
        k = float(r @ r)
        if np.isnan(run.k_start):
            run.k_start = k
        if k < run.k_best:
            run.k_best = k
            run.history.append((clock() - t_start, k))
        return r

    def jac(x: np.ndarray) -> np.ndarray:
        if "x" not in cache or not np.array_equal(cache["x"], x):
            resid(x)
        if "x" not in cache:  # the nominal run failed: no derivative information
            return np.zeros((target.size, x.size))
        ctl = unpack(x)
        d_c = np.zeros((t.size, n, l_int, n))  # ∂φ(t)/∂c_{l,i}
        d_psi0 = np.zeros((t.size, n, l_int, n))
        for l in range(l_int):
            a = l / l_int
            sel = t >= a
            y0 = cache["states"][l]
            for i in range(n):
                for which, arr, base in (("c", d_c, ctl.c), ("psi0", d_psi0, ctl.psi0)):
                    check_cap()
                    h = 1e-4 * max(abs(base[l, i]), c_scale * 1e-2) if which == "c" else 1e-4
                    val = base.copy()
                    val[l, i] += h
                    pert = Control(c=val, psi0=ctl.psi0) if which == "c" else Control(c=ctl.c, psi0=val)
                    fw = sim(pert, y0, a, t[sel])
                    if fw.success:
                        arr[sel, :, l, i] = (fw.phi - cache["phi"][sel]) / h
        j_u = np.einsum("tjli,ilk->tjik", d_c, dcdu).reshape(t.size * n, n * l_int)
        return np.hstack([j_u, d_psi0.reshape(t.size * n, l_int * n)]) * norm

    try:
        sol = least_squares(resid, x0, jac=jac, bounds=(lb, ub), method="trf", x_scale=1.0,
                            max_nfev=10**6, ftol=1e-10, xtol=1e-10, gtol=1e-10)
        run.stopped = f"converged ({sol.message.split('.')[0]})"
    except _Cap:
        run.stopped = "time cap"
    run.cpu, run.wall = clock() - t_start, time.perf_counter() - w_start
    return run


def _g(x: float) -> str:
    return f"{x:.3g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cap", type=float, default=30.0, help="CPU-time cap of each direct run, s")
    ap.add_argument("--wall-cap", type=float, default=60.0, help="wall-time cap of each direct run, s")
    ap.add_argument("--cases", default=",".join(f"{n}x{l}" for n, l in CASES), help="NxL,NxL,...")
    args = ap.parse_args()
    cases = [tuple(int(v) for v in c.split("x")) for c in args.cases.split(",") if c]

    t_gen = time.perf_counter()
    traces = {c: beat_trace(*c) for c in cases}
    t_gen = time.perf_counter() - t_gen
    fit(traces[cases[0]], n_intervals=cases[0][1])  # numba compile / cache load, not timed

    rows = []
    for n, l_int in cases:
        tr = traces[(n, l_int)]
        best = None
        for _ in range(3):  # best of 3 for the inverse timings
            r = fit(tr, n_intervals=l_int, damping=DAMPING)
            if best is None or r.timings["total"] < best.timings["total"]:
                best = r
        k_inv, t_inv, t_id = best.K_mean, best.timings["total"], best.timings["identification"]
        d = direct_fit(best, cap=args.cap, wall_cap=args.wall_cap)
        t_eq = d.time_to(k_inv)
        rows.append((n, l_int, best, k_inv, t_inv, t_id, d, t_eq))
        status = f"reached K_inv at {t_eq:.1f} s" if t_eq is not None else "K_inv not reached"
        print(f"# N={n} L={l_int}: inverse K={k_inv:.3g} in {t_inv:.3f} s; direct best K={d.k_best:.3g} "
              f"after {d.n_sims} sims, {d.cpu:.0f} s CPU, {d.wall:.0f} s wall ({d.stopped}; {status})", flush=True)

    print(f"\n## Direct (forward simulation in least squares) against inverse (`fit`), cap {args.cap:g} CPU s\n")
    print("Synthetic travelling-bend beats, 100 frames, 0.3° noise, b = 5000, one thread; all times are CPU "
          f"seconds of this process (the machine is shared; load average at start {os.getloadavg()[0]:.1f}). "
          f"Beat generation (cached, not counted): {t_gen:.0f} s.\n")
    print("| N | L | unknowns 2NL | inverse K | inverse fit s | direct K at start | direct best K "
          "| direct CPU s (wall) | forward sims | s per sim | direct time to inverse K | ratio vs whole fit |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n, l_int, _, k_inv, t_inv, _t_id, d, t_eq in rows:
        per_sim = d.sim_time / max(d.n_sims, 1)
        if t_eq is not None:
            when, r_fit = f"{t_eq:.1f} s", f"{t_eq / t_inv:,.0f}×"
        else:
            when = f"not reached within {d.cpu:.0f} s (best K {d.k_best:.3g})"
            r_fit = f"> {d.cpu / t_inv:,.0f}×"
        print(f"| {n} | {l_int} | {2 * n * l_int} | {k_inv:.3g} | {t_inv:.3f} | {d.k_start:.3g} "
              f"| {d.k_best:.3g} | {d.cpu:.0f} ({d.wall:.0f}) | {d.n_sims} | {per_sim:.4f} | {when} | {r_fit} |")
    print("\nK = mean over rods of ∫₀¹(φ_i − φ̃_i)² dt against the same smoothed angles. The direct run "
          "enforces the same constraints (monotone c chain from its own resets at the ψ̃ peaks, ψ⁰ bounds) "
          "and uses the compiled BDF3 at rtol 1e-7 (tighter than the fit's 1e-4 so that forward "
          "differences with relative step 1e-4 are not noise); a simulation from an interval start to "
          "the end of the cycle counts as one sim. Ratios with '>' are lower bounds: the direct run had "
          "not reached the inverse K when it was stopped.")

if __name__ == "__main__":
    main()
