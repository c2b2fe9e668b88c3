"""Output-error fit: is a free-law coefficient's error the estimator's, or the data's?

``cilia diagnose`` fits an effect's θ by the held-out trajectory error, with the control
re-identified from the smoothed training beats by the inverse method at every θ. Under
the paper's law its coefficients are far off (README, matrix section). This script asks
whether a fuller fit does better: the whole model (the free law's c and ψ⁰ on every
interval, θ, and the chain's state at every switch) fitted to the raw angles of all
beats at once by least squares, with the forward problem in the loop. That is the
maximum-likelihood fit under Gaussian angle noise.

It is multiple shooting (one segment per law interval, continuity as weighted residuals,
the Jacobian by finite differences of each segment on two processes), started from the
inverse method's control. ``--fix`` holds the effect's coefficients at a value: the
profile of the likelihood. Each run prints the cost ½Σr² of the angle residuals, and the
same cost of the noise-free truth for comparison.

Run: ``python benchmarks/bench_output_error.py --truth quadratic_damping --draw 0
[--fix 2000] [--nfev 40]`` (N = 20, 3 beats × 100 frames, 0.1°: 40 evaluations took
202–342 s). At 40 evaluations the fits have not converged (README, matrix section):
their costs are not yet a profile of the likelihood.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_diagnose as bd  # noqa: E402

from cilia_core.diagnose import beat_index  # noqa: E402
from cilia_core.effects import make_effect  # noqa: E402
from cilia_core.forward import Control, simulate  # noqa: E402
from cilia_core.smoothing import fold_phase, smooth_periodic  # noqa: E402
from cilia_core.trajectory import (  # noqa: E402
    Fold,
    LawSpec,
    fit_effect,
    force_space_start,
    identify_control,
    make_folds,
)

DAMPING = 5000.0
RTOL, ATOL = 1e-6, 1e-8  # tight enough for finite differences of step H
H = 1e-6
W_CONT = 10.0  # weight of the continuity residuals (state jumps between segments)
RATE_SCALE = 10.0  # rad per cycle: rates are fitted in these units


class Problem:
    """The multiple-shooting least-squares problem of one trace under one free law."""

    def __init__(self, phase: np.ndarray, phi: np.ndarray, spec: LawSpec, effect, theta0,
                 c0: np.ndarray):
        self.phi, self.spec, self.eff = phi, spec, effect
        self.n, self.nl = phi.shape[1], spec.size
        s = phase - spec.shift  # the law's own time, unwrapped
        self.s_obs = s
        end = s[-1] + 1e-9
        lo, hi = int(np.floor(s[0] * self.nl)) + 1, int(np.ceil(end * self.nl))
        bounds = [s[0], *(k / self.nl for k in range(lo, hi)), end]
        self.segs = list(zip(bounds[:-1], bounds[1:], strict=True))
        self.m = len(self.segs)
        self.interval = [int(np.floor(a * self.nl + 1e-9)) % self.nl for a, _ in self.segs]
        self.obs = [np.flatnonzero((s >= a) & ((s < b) if k < self.m - 1 else True))
                    for k, (a, b) in enumerate(self.segs)]
        assert sum(o.size for o in self.obs) == s.size
        self.theta_scale = np.abs(np.asarray(theta0, dtype=float)) + 1e-3
        self.c_scale = np.maximum(np.abs(c0), 1.0)  # the starting control's stiffness
        self.rows = np.cumsum([0] + [o.size * self.n + (2 * self.n if k < self.m - 1 else 0)
                                     for k, o in enumerate(self.obs)])
        self.n_res = int(self.rows[-1])

    # parameters: c / c_scale (L, N), ψ⁰ (L, N), θ / θ_scale, states (M, 2N), rates scaled
    def pack(self, ctl: Control, theta, states) -> np.ndarray:
        return np.concatenate([(ctl.c / self.c_scale).ravel(), ctl.psi0.ravel(),
                               np.asarray(theta) / self.theta_scale, states.ravel()])

    def split(self, p):
        ln = self.nl * self.n
        k = self.eff.n_coef
        c = p[:ln].reshape(self.nl, self.n) * self.c_scale
        return (c, p[ln:2 * ln].reshape(self.nl, self.n), p[2 * ln:2 * ln + k] * self.theta_scale,
                p[2 * ln + k:].reshape(self.m, 2 * self.n))

    def segment(self, k: int, p) -> np.ndarray | None:
        """Segment k's angle residuals, then its end state (rates scaled); None if it failed."""
        c, psi0, theta, x = self.split(p)
        a, b = self.segs[k]
        n = self.n
        extras = [self.eff.bind(theta, n_rods=n)] if np.any(theta) else []
        try:
            fw = simulate(Control(c, psi0), damping=DAMPING, phi0=x[k, :n],
                          dphi0=x[k, n:] * RATE_SCALE, t_span=(a, b),
                          t_eval=np.append(self.s_obs[self.obs[k]], b), extras=extras,
                          rtol=RTOL, atol=ATOL)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError, RuntimeError):
            return None
        out = np.concatenate([(fw.phi[:-1] - self.phi[self.obs[k]]).ravel(), fw.phi[-1],
                              fw.dphi[-1] / RATE_SCALE])
        return out if fw.success and np.all(np.isfinite(out)) else None

    def columns(self, k: int) -> list[int]:
        """The parameters segment k depends on: its interval's c and ψ⁰, θ, its start state."""
        ln, n, j, nc = self.nl * self.n, self.n, self.interval[k], self.eff.n_coef
        return ([j * n + i for i in range(n)] + [ln + j * n + i for i in range(n)]
                + list(range(2 * ln, 2 * ln + nc))
                + [2 * ln + nc + k * 2 * n + i for i in range(2 * n)])

    def residual(self, p) -> np.ndarray:
        x = self.split(p)[3]
        parts = []
        for k in range(self.m):
            o = self.segment(k, p)
            if o is None:
                return np.full(self.n_res, 1.0)
            no = self.obs[k].size * self.n
            parts.append(o[:no])
            if k < self.m - 1:
                parts.append(W_CONT * (x[k + 1] - o[no:]))
        return np.concatenate(parts)

    def angle_cost(self, r: np.ndarray) -> float:
        keep = np.concatenate([np.arange(self.rows[k], self.rows[k] + o.size * self.n)
                               for k, o in enumerate(self.obs)])
        return 0.5 * float(np.sum(r[keep] ** 2))


_PROBLEM: Problem | None = None
_P: np.ndarray | None = None


def _segment_jacobian(k: int):
    base = _PROBLEM.segment(k, _P)
    cols = _PROBLEM.columns(k)
    if base is None:
        return k, cols, None
    block = np.zeros((base.size, len(cols)))
    for j, col in enumerate(cols):
        q = _P.copy()
        q[col] += H
        o = _PROBLEM.segment(k, q)
        block[:, j] = 0.0 if o is None else (o - base) / H
    return k, cols, block


def jacobian(prob: Problem, p: np.ndarray) -> np.ndarray:
    global _PROBLEM, _P
    _PROBLEM, _P = prob, p
    with mp.get_context("fork").Pool(2) as pool:
        blocks = pool.map(_segment_jacobian, range(prob.m))
    jac = np.zeros((prob.n_res, p.size))
    n = prob.n
    for k, cols, block in blocks:
        if block is None:
            continue
        r0, no = prob.rows[k], prob.obs[k].size * n
        jac[r0:r0 + no, cols] = block[:no]
        if k < prob.m - 1:
            jac[r0 + no:r0 + no + 2 * n, cols] = -W_CONT * block[no:]
            nxt = prob.columns(k + 1)[-2 * n:]
            jac[r0 + no:r0 + no + 2 * n, nxt] += W_CONT * np.eye(2 * n)
    return jac


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--truth", default="quadratic_damping", choices=("fluid_drag", "quadratic_damping"))
    ap.add_argument("--effect", default=None, help="the effect fitted (default: the truth)")
    ap.add_argument("--draw", type=int, default=0)
    ap.add_argument("--offset", type=float, default=0.3, help="the free law's grid offset (truth: 0.3)")
    ap.add_argument("--fix", type=float, nargs="*", default=None,
                    help="hold the coefficients at these values (a profile point)")
    ap.add_argument("--nfev", type=int, default=40)
    args = ap.parse_args()

    clean = bd.clean_beats("paper", args.truth, 20)[100]
    trace = bd.noisy(clean, 0.1, 1000 + args.draw, "output-error")
    phase = (trace.time - trace.time[0]) / trace.period
    phi = trace.phi
    effect = make_effect(args.effect or args.truth)
    spec = LawSpec("free", 10, args.offset)
    wrapped = fold_phase(trace.time, trace.period)
    beat, complete = beat_index(trace.time, trace.period)
    folds, _ = make_folds(wrapped, phi, beat, complete, damping=DAMPING)
    t0 = time.perf_counter()
    held = fit_effect(folds, spec, effect, start=force_space_start(folds[0], spec, effect))
    print(f"held-out trajectory fit (as diagnose): {dict(zip(effect.coefficients, held.theta, strict=True))}"
          f" in {time.perf_counter() - t0:.1f} s")
    theta0 = held.theta if args.fix is None else np.asarray(args.fix, dtype=float)
    whole = Fold(smooth_periodic(wrapped, phi), wrapped, phi, DAMPING)
    ctl = identify_control(whole, spec, effects=[effect], theta=theta0)
    prob = Problem(phase, phi, spec, effect, theta0, ctl.c)
    states = np.array([np.concatenate([q, dq / RATE_SCALE]) for q, dq in
                       (whole.state0(spec.shift + np.mod(a, 1.0)) for a, _ in prob.segs)])
    p0 = prob.pack(ctl, theta0, states)
    free = np.ones(p0.size, bool)
    if args.fix is not None:
        k = 2 * prob.nl * prob.n
        free[k:k + effect.n_coef] = False

    def full(q):
        p = p0.copy()
        p[free] = q
        return p

    t0 = time.perf_counter()
    sol = least_squares(lambda q: prob.residual(full(q)), p0[free],
                        jac=lambda q: jacobian(prob, full(q))[:, free],
                        method="trf", x_scale="jac", max_nfev=args.nfev)
    theta = prob.split(full(sol.x))[2]
    truth_cost = 0.5 * float(np.sum((clean.phi_clean - phi) ** 2))
    print(f"output-error fit{' (fixed)' if args.fix is not None else ''}: "
          f"{dict(zip(effect.coefficients, np.round(theta, 3), strict=True))}; angle cost "
          f"{prob.angle_cost(sol.fun):.4e} (noise-free truth: {truth_cost:.4e}); "
          f"{sol.nfev} evaluations, {time.perf_counter() - t0:.0f} s; {sol.message}")


if __name__ == "__main__":
    main()
