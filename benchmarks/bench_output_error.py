"""Output-error fit: is a free-law coefficient's error the estimator's, or the data's?

``cilia diagnose`` fits an effect's θ by the held-out trajectory error, with the control
re-identified from the smoothed training beats by the inverse method at every θ. Under
the paper's law its coefficients are far off (README, matrix section). This script fits
the whole model (the free law's c and ψ⁰ on every interval, θ, and the chain's state at
the first frame) to the raw angles of all beats at once by least squares, with the
forward problem in the loop: the maximum-likelihood fit under Gaussian angle noise. It
starts from the diagnosis: θ from the held-out fit, the control from the inverse method.

One forward run over the whole record (single shooting); the Jacobian is the chained
segment sensitivities of ``bench_information.Sensitivity`` (central differences per law
interval, two processes), ~6 s at N = 20. ``scipy.optimize.least_squares`` ("lm" by
default; "trf" keeps c ≥ 0 and θ ≥ 0). At the end it prints the Cramér–Rao standard
deviation of θ at the fit, with the control fitted.

Run: ``python benchmarks/bench_output_error.py --truth quadratic_damping --draw 0
[--effect wall_drag] [--offset 0.3] [--nfev 150]`` (N = 20, 3 beats × 100 frames, 0.1°:
150 evaluations took 18–40 min; README, matrix section).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_diagnose as bd  # noqa: E402
import bench_information as bi  # noqa: E402

from cilia_core.diagnose import beat_index  # noqa: E402
from cilia_core.effects import make_effect  # noqa: E402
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
SOLVER = {"h": 1e-3, "method": "BDF3", "rtol": 1e-6, "atol": 1e-8}  # checked against Radau 1e-8


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--truth", default="quadratic_damping", choices=("fluid_drag", "quadratic_damping"))
    ap.add_argument("--effect", default=None, choices=("fluid_drag", "wall_drag", "quadratic_damping"),
                    help="the effect fitted (default: the truth)")
    ap.add_argument("--draw", type=int, default=0)
    ap.add_argument("--offset", type=float, default=0.3, help="the free law's grid offset (truth: 0.3)")
    ap.add_argument("--nfev", type=int, default=150)
    ap.add_argument("--method", default="lm", choices=("lm", "trf"))
    args = ap.parse_args()

    clean = bd.clean_beats("paper", args.truth, 20)[100]
    trace = bd.noisy(clean, 0.1, 1000 + args.draw, "output-error")
    phi = trace.phi
    n_beats = phi.shape[0] // 100
    effect = make_effect(args.effect or args.truth)
    spec = LawSpec("free", 10, args.offset)
    wrapped = fold_phase(trace.time, trace.period)
    beat, complete = beat_index(trace.time, trace.period)
    folds, _ = make_folds(wrapped, phi, beat, complete, damping=DAMPING)
    t0 = time.perf_counter()
    held = fit_effect(folds, spec, effect, start=force_space_start(folds[0], spec, effect))
    theta0 = np.asarray(held.theta, dtype=float)
    print(f"held-out trajectory fit (as diagnose): {dict(zip(effect.coefficients, theta0, strict=True))}"
          f" in {time.perf_counter() - t0:.1f} s", flush=True)
    whole = Fold(smooth_periodic(wrapped, phi), wrapped, phi, DAMPING)
    ctl = identify_control(whole, spec, effects=[effect], theta=theta0)
    q, dq = whole.state0(0.0)
    # the law's own time s = phase − shift, one cycle on so that it stays positive
    start = bi.Truth("paper", ctl, theta0, np.concatenate([q, dq]), 1.0 - spec.shift)
    ref = bi.Sensitivity(start, effect, n_beats, **SOLVER)
    n_u, n_t = ref.n_u, effect.n_coef
    unit = ref.units  # the fit's fixed units

    def sensitivity(x: np.ndarray) -> bi.Sensitivity:
        p = x * unit
        model = bi.Truth("paper", start.build(p[:n_u]), p[n_u:n_u + n_t], p[n_u + n_t:], start.t0)
        return bi.Sensitivity(model, effect, n_beats, **SOLVER)

    calls = [0]

    def residual(x: np.ndarray) -> np.ndarray:
        s = sensitivity(x)
        try:
            r = s.whole(s.u, s.truth.theta) - phi.ravel()
        except RuntimeError:  # a failed run: a large, flat residual the step is rejected on
            r = np.full(phi.size, 1.0)
        calls[0] += 1
        if calls[0] % 10 == 0:
            print(f"  evaluation {calls[0]}: angle cost {0.5 * np.sum(r ** 2):.5e}, "
                  f"θ {np.round(s.truth.theta, 2)}", flush=True)
        return r

    def jacobian(x: np.ndarray) -> np.ndarray:
        s = sensitivity(x)
        return bi.chained_jacobian(s)[0] * (unit / s.units)[None, :]

    x0 = ref.parameters / unit
    x0[:n_u // 2] = np.maximum(x0[:n_u // 2], 1e-6)  # c ≥ 0 (the bounds of "trf")
    lower = np.full(x0.size, -np.inf)
    lower[:n_u // 2] = 0.0
    lower[n_u:n_u + n_t] = 0.0
    truth_cost = 0.5 * float(np.sum((clean.phi_clean - phi) ** 2))
    print(f"start: angle cost ½Σr² {0.5 * np.sum(residual(x0) ** 2):.4e} "
          f"(the noise-free truth's: {truth_cost:.4e})", flush=True)
    calls[0] = 0  # count the fit's own evaluations
    t0 = time.perf_counter()
    sol = least_squares(residual, x0, jac=jacobian, method=args.method, x_scale="jac",
                        bounds=(lower, np.inf) if args.method == "trf" else (-np.inf, np.inf),
                        max_nfev=args.nfev)
    theta = sol.x[n_u:n_u + n_t] * unit[n_u:n_u + n_t]
    jac = jacobian(sol.x)
    sd = [bi.theta_bound(jac, ref, i, np.deg2rad(0.1)) * unit[n_u + i] for i in range(n_t)]
    fitted = ", ".join(f"{c} = {v:.4g} ± {e:.3g}" for c, v, e in zip(effect.coefficients, theta, sd, strict=True))
    print(f"output-error fit: {fitted} (± Cramér–Rao at the fit); angle cost {sol.cost:.4e} "
          f"(noise-free truth: {truth_cost:.4e}); {sol.nfev} evaluations, "
          f"{time.perf_counter() - t0:.0f} s; {sol.message}")


if __name__ == "__main__":
    main()
