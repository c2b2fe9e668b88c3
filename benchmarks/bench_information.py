"""Cramér–Rao bound: how closely could any unbiased estimator pin an effect's coefficients?

Issue 10 asks for coefficients within 15% at 3 beats × 100 frames and 0.1°. Under the
paper's law the diagnosis misses that by far (README, matrix section). This script asks
what the data themselves allow. At the truth (the matrix's own beat, noise-free, its own
control law), it computes the sensitivity J = ∂φ(t_k)/∂p of every recorded angle to every
parameter a fit has to find: the law's control (the free law's c and ψ⁰ on each interval,
or the smooth law's c and harmonics), the effect's θ and the chain's state at the first
frame. With Gaussian angle noise σ, the Fisher information is JᵀJ/σ², and the smallest
standard deviation an unbiased estimator of θ_j can have is σ/‖(I − P)J_j‖, with P the
projection onto the other columns: what is left of θ_j's effect on the angles once the
control has absorbed what it can. It is also printed with the control known (only θ and
the start fitted), to show what the control costs.

J is built by segments: the record is cut at the law's switches (the paper's law) or at
tenths of a cycle (the smooth law); each segment's sensitivities to its start state, the
control it uses and θ are central differences of the forward problem, on two processes;
they are chained by the state's sensitivity. Four columns are checked against central
differences of one run over the whole record (``--check``).

``--rival wall_drag`` adds a rival effect's coefficients to J at 0 and prints the
noncentrality λ = ‖(I − P)Jθ‖²/σ², P projecting onto the control, the start and the
rival: the expected Δχ² between the truth and the best rival model, linearised at the
truth. An efficient test prefers the truth with probability Φ(√λ/2) (Δχ² ≈ N(λ, 4λ)
between models of the same size).

Run: ``python benchmarks/bench_information.py --family paper --truth quadratic_damping
[--beats 3] [--frames 13 --noise-deg 1] [--check]``. With the default BDF3 at rtol 1e-6,
J took 5 s at N = 20, 3 beats (after about a minute making the truth); with
``--method Radau --rtol 1e-8 --atol 1e-10`` 7.5 min, for a bound 1% apart (README, matrix
section).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import norm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_diagnose as bd  # noqa: E402

from cilia_core.effects import make_effect  # noqa: E402
from cilia_core.forward import Control, simulate, simulate_periodic  # noqa: E402
from cilia_core.laws import SmoothControl  # noqa: E402

N_RODS, DAMPING = 20, 5000.0
RATE_SCALE = 10.0  # rad per cycle: a unit step of a rate
SMOOTH_SEGMENT = 0.1  # cycles: the smooth law's segments (it has no switches)


@dataclass
class Truth:
    """A matrix beat's truth: its control as a parameter vector, θ, and the first frame's state."""

    family: str
    control: Control
    theta: np.ndarray
    x0: np.ndarray  # (2N,) φ and φ̇ at the first frame
    t0: float  # the first frame's time in the law's own cycle

    @property
    def n(self) -> int:
        return self.x0.size // 2

    def control_vector(self) -> tuple[np.ndarray, np.ndarray]:
        """The control's parameters and the unit of each (a step of one unit is one `scale`)."""
        if self.family == "paper":
            u = np.concatenate([self.control.c.ravel(), self.control.psi0.ravel()])
            return u, np.concatenate([self.control.c.ravel(), np.ones(self.control.psi0.size)])
        ctl: SmoothControl = self.control
        # d = c·ψ⁰: a unit of d_i is c_i × 1 rad of the equilibrium
        u = np.concatenate([ctl.stiffness, ctl.d_coef.ravel()])
        return u, np.concatenate([ctl.stiffness, np.tile(ctl.stiffness, ctl.d_coef.shape[0])])

    def build(self, u: np.ndarray) -> Control:
        n = self.n
        if self.family == "paper":
            half = u.size // 2
            return Control(u[:half].reshape(-1, n), u[half:].reshape(-1, n))
        return SmoothControl.build(u[:n], u[n:].reshape(-1, n))


def make_truth(family: str, truth: str, *, harmonics: int | None = None) -> tuple[Truth, object]:
    """The matrix beat's truth; ``harmonics`` pads the smooth law's d with zero harmonics
    (the same motion, fitted with a richer law, as the ladder's M = 3 or 4 would)."""
    effect = make_effect(truth)
    theta = effect.coef_vector(bd.coefficients(family, truth))
    extras = [effect.bind(theta, n_rods=N_RODS)]
    ctl = bd.control_for(family, N_RODS, extras)
    res, _ = simulate_periodic(ctl, damping=DAMPING, phi0=np.cumsum(ctl.psi0[0]), extras=extras,
                               tol=1e-6, n_eval=200, method="BDF")
    off = bd.PHASE_OFFSET[family]
    fw = simulate(ctl, damping=DAMPING, phi0=res.phi[0], dphi0=res.dphi[0], t_span=(0.0, off),
                  t_eval=np.array([off]), extras=extras, method="Radau", rtol=1e-10, atol=1e-12)
    if harmonics is not None and family == "smooth":
        d = np.zeros((2 * harmonics + 1, ctl.d_coef.shape[1]))
        rows = min(d.shape[0], ctl.d_coef.shape[0])
        d[:rows] = ctl.d_coef[:rows]
        if rows < ctl.d_coef.shape[0]:
            raise ValueError(f"the truth has {ctl.n_harmonics} harmonics; pad, do not cut")
        ctl = SmoothControl.build(ctl.stiffness, d)
    return Truth(family, ctl, theta, np.concatenate([fw.phi[-1], fw.dphi[-1]]), off), effect


class EffectPair:
    """Two effects side by side, θ = (θ_a, θ_b): the truth's effect and a rival at θ_b = 0.

    With both in J, the rival's columns can stand in for the truth's: what is left of the
    truth's signal once the rival and the control have absorbed what they can says whether
    any test could tell the two apart.
    """

    def __init__(self, a, b):
        self.a, self.b = a, b
        self.name = f"{a.name}+{b.name}"
        self.coefficients = (*a.coefficients, *(f"{b.name}.{c}" for c in b.coefficients))
        self.n_coef = a.n_coef + b.n_coef

    def bind_all(self, theta: np.ndarray, *, n_rods: int) -> list:
        na = self.a.n_coef
        return [self.a.bind(theta[:na], n_rods=n_rods), self.b.bind(theta[na:], n_rods=n_rods)]


def with_rival(truth: Truth, effect, rival: str) -> tuple[Truth, EffectPair]:
    """The same truth with a rival effect added at zero."""
    pair = EffectPair(effect, make_effect(rival))
    theta = np.concatenate([truth.theta, np.zeros(pair.b.n_coef)])
    return Truth(truth.family, truth.control, theta, truth.x0, truth.t0), pair


def theta_unit(theta: np.ndarray) -> np.ndarray:
    """Each coefficient's unit: its size, but not below 5% of the largest (ξ_t may sit at 0)."""
    a = np.abs(np.asarray(theta, dtype=float))
    return np.maximum(a, max(0.05 * float(a.max(initial=0.0)), 1e-9))


class Sensitivity:
    """J = ∂φ(t_k)/∂p by segments, p = (control, θ, x0), each in its own unit."""

    def __init__(self, truth: Truth, effect, n_beats: int, *, frames_per_beat: int = 100,
                 h: float, method: str, rtol: float, atol: float):
        self.truth, self.effect, self.h = truth, effect, h
        self.method, self.rtol, self.atol = method, rtol, atol
        n = truth.n
        self.t_obs = truth.t0 + np.arange(frames_per_beat * n_beats) / frames_per_beat
        end = self.t_obs[-1] + 1e-9
        if truth.family == "paper":
            nl = truth.control.n_intervals
            cuts = [k / nl for k in range(int(np.floor(truth.t0 * nl)) + 1, int(np.ceil(end * nl)))]
        else:
            step = SMOOTH_SEGMENT
            cuts = [k * step for k in range(int(np.floor(truth.t0 / step)) + 1, int(np.ceil(end / step)))]
        bounds = [truth.t0, *cuts, end]
        self.segs = list(zip(bounds[:-1], bounds[1:], strict=True))
        last = len(self.segs) - 1
        self.obs = [np.flatnonzero((self.t_obs >= a) & ((self.t_obs < b) if k < last else True))
                    for k, (a, b) in enumerate(self.segs)]
        assert sum(o.size for o in self.obs) == self.t_obs.size
        self.u, self.u_unit = truth.control_vector()
        self.n_u, self.n_t = self.u.size, effect.n_coef
        self.x_unit = np.concatenate([np.ones(n), np.full(n, RATE_SCALE)])
        self.t_unit = theta_unit(truth.theta)

    @property
    def parameters(self) -> np.ndarray:
        """p = (control, θ, x0), in natural units: J's columns, in this order."""
        return np.concatenate([self.u, self.truth.theta, self.truth.x0])

    @property
    def units(self) -> np.ndarray:
        """The unit of each of J's columns (J is per unit)."""
        return np.concatenate([self.u_unit, self.t_unit, self.x_unit])

    def control_columns(self, k: int) -> np.ndarray:
        """The control parameters segment k uses: its interval's c and ψ⁰, or all of the smooth law."""
        if self.truth.family != "paper":
            return np.arange(self.n_u)
        n, nl = self.truth.n, self.truth.control.n_intervals
        j = int(np.floor(self.segs[k][0] * nl + 1e-9)) % nl
        half = self.n_u // 2
        return np.concatenate([np.arange(j * n, (j + 1) * n), half + np.arange(j * n, (j + 1) * n)])

    def extras(self, theta: np.ndarray) -> list:
        """The effect (or an :class:`EffectPair`'s two) bound at θ, for the forward problem."""
        bind_all = getattr(self.effect, "bind_all", None)
        n = self.truth.n
        return bind_all(theta, n_rods=n) if bind_all else [self.effect.bind(theta, n_rods=n)]

    def run(self, k: int, x: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Segment k from state x: its frames' angles, then its end state."""
        n = self.truth.n
        a, b = self.segs[k]
        fw = simulate(self.truth.build(u), damping=DAMPING, phi0=x[:n], dphi0=x[n:], t_span=(a, b),
                      t_eval=np.append(self.t_obs[self.obs[k]], b),
                      extras=self.extras(theta), method=self.method,
                      fallback="none", rtol=self.rtol, atol=self.atol)
        if not fw.success:
            raise RuntimeError(f"segment {k}: {fw.message}")
        return np.concatenate([fw.phi[:-1].ravel(), fw.phi[-1], fw.dphi[-1]])

    def trajectory(self) -> tuple[list[np.ndarray], np.ndarray]:
        """The truth's state at every segment's start (and the end), and its angles at the frames."""
        n = self.truth.n
        xs, angles = [self.truth.x0], []
        for k in range(len(self.segs)):
            out = self.run(k, xs[-1], self.u, self.truth.theta)
            angles.append(out[:-2 * n])
            xs.append(out[-2 * n:])
        return xs, np.concatenate(angles)

    def segment_block(self, k: int, x: np.ndarray) -> np.ndarray:
        """∂(segment k's output)/∂(x_k, its control, θ), per unit of each."""
        cols = self.control_columns(k)
        n2 = 2 * self.truth.n
        nvar = n2 + cols.size + self.n_t
        block = []
        for i in range(nvar):
            out = []
            for sign in (1.0, -1.0):
                dx, u, th = x.copy(), self.u.copy(), self.truth.theta.copy()
                step = sign * self.h
                if i < n2:
                    dx[i] += step * self.x_unit[i]
                elif i < n2 + cols.size:
                    col = cols[i - n2]
                    u[col] += step * self.u_unit[col]
                else:
                    th[i - n2 - cols.size] += step * self.t_unit[i - n2 - cols.size]
                out.append(self.run(k, dx, u, th))
            block.append((out[0] - out[1]) / (2 * self.h))
        return np.array(block).T

    def jacobian(self, blocks: list[np.ndarray]) -> np.ndarray:
        """Chain the segments: S_k = ∂x_k/∂p, J's rows of segment k from its block and S_k."""
        n, n2 = self.truth.n, 2 * self.truth.n
        p = self.n_u + self.n_t + n2
        it = self.n_u + np.arange(self.n_t)
        s = np.zeros((n2, p))
        s[:, self.n_u + self.n_t:] = np.eye(n2)  # the start state, per unit
        jac = np.zeros((self.t_obs.size * n, p))
        for k, blk in enumerate(blocks):
            cols = self.control_columns(k)
            no = self.obs[k].size * n
            d = blk[:, :n2] @ s
            d[:, cols] += blk[:, n2:n2 + cols.size]
            d[:, it] += blk[:, n2 + cols.size:]
            r0 = self.obs[k][0] * n
            jac[r0:r0 + no] = d[:no]
            s = d[no:] / self.x_unit[:, None]
        return jac

    def whole(self, u: np.ndarray, theta: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """One run over the whole record (the check of the chained J)."""
        n = self.truth.n
        x0 = self.truth.x0 if x0 is None else x0
        fw = simulate(self.truth.build(u), damping=DAMPING, phi0=x0[:n], dphi0=x0[n:],
                      t_span=(self.t_obs[0], self.t_obs[-1] + 1e-9), t_eval=self.t_obs,
                      extras=self.extras(theta), method=self.method,
                      fallback="none", rtol=self.rtol, atol=self.atol)
        if not fw.success:
            raise RuntimeError(fw.message)
        return fw.phi.ravel()


def unexplained(jac: np.ndarray, y: np.ndarray, others: np.ndarray) -> float:
    """‖(I − P)y‖, P projecting onto J's columns ``others``: what they cannot absorb of y."""
    a = jac[:, others]
    coef, *_ = np.linalg.lstsq(a, y, rcond=1e-12)
    return float(np.linalg.norm(y - a @ coef))


def bound(jac: np.ndarray, target: int, others: np.ndarray, sigma: float) -> float:
    """σ/‖(I − P)J_target‖: the Cramér–Rao standard deviation, in the target's unit."""
    return sigma / unexplained(jac, jac[:, target], others)


def noncentrality(jac: np.ndarray, signal: np.ndarray, others: np.ndarray, sigma: float) -> float:
    """‖(I − P)s‖²/σ², s = J·signal: the expected Δχ² by which the best model spanned by
    ``others`` (noise-free, linearised) falls short of the truth."""
    return unexplained(jac, jac @ signal, others) ** 2 / sigma**2


def theta_bound(jac: np.ndarray, sens: Sensitivity, i: int, sigma: float) -> float:
    """The bound on θ_i with every other parameter fitted (the control too), in θ_i's unit."""
    t = sens.n_u + i
    return bound(jac, t, np.setdiff1d(np.arange(jac.shape[1]), [t]), sigma)


_SENS: Sensitivity | None = None
_STATES: list[np.ndarray] = []


def _block(k: int) -> np.ndarray:
    return _SENS.segment_block(k, _STATES[k])


def chained_jacobian(sens: Sensitivity) -> tuple[np.ndarray, np.ndarray]:
    """J (per unit) from the segments' blocks on two processes, and the angles of the run."""
    global _SENS, _STATES
    _STATES, angles = sens.trajectory()
    _SENS = sens
    with mp.get_context("fork").Pool(2) as pool:
        blocks = pool.map(_block, range(len(sens.segs)))
    return sens.jacobian(blocks), angles


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", default="paper", choices=("paper", "smooth"))
    ap.add_argument("--truth", default="quadratic_damping", choices=("fluid_drag", "quadratic_damping"))
    ap.add_argument("--beats", type=int, default=3)
    ap.add_argument("--harmonics", type=int, default=None,
                    help="smooth law: fit with this many harmonics (the truth has 2)")
    ap.add_argument("--frames", type=int, default=100, help="frames per beat")
    ap.add_argument("--noise-deg", type=float, default=0.1)
    ap.add_argument("--method", default="BDF3", choices=("Radau", "BDF3"))
    ap.add_argument("--rtol", type=float, default=1e-6)
    ap.add_argument("--atol", type=float, default=1e-8)
    ap.add_argument("--h", type=float, default=1e-3, help="the difference step, per unit")
    ap.add_argument("--check", action="store_true", help="check four columns against one whole run")
    ap.add_argument("--rival", default=None, choices=("wall_drag", "fluid_drag", "quadratic_damping",
                                                      "viscoelastic_memory", "cubic_stiffness"),
                    help="add a rival effect at 0: could any test tell the truth from it?")
    ap.add_argument("--save", type=Path, default=None, help="save J here (.npy)")
    args = ap.parse_args()

    t0 = time.perf_counter()
    truth, effect = make_truth(args.family, args.truth, harmonics=args.harmonics)
    n_true = effect.n_coef
    if args.rival:
        truth, effect = with_rival(truth, effect, args.rival)
    sens = Sensitivity(truth, effect, args.beats, frames_per_beat=args.frames, h=args.h,
                       method=args.method, rtol=args.rtol, atol=args.atol)
    print(f"{args.family} law, {args.truth} {dict(zip(effect.coefficients, truth.theta, strict=True))}, "
          f"N = {truth.n}, {args.beats} beats × {args.frames} frames: {len(sens.segs)} segments, "
          f"{sens.n_u} control parameters ({time.perf_counter() - t0:.0f} s to set up)", flush=True)
    jac, chained = chained_jacobian(sens)
    print(f"J: {jac.shape[0]} angles × {jac.shape[1]} parameters, {time.perf_counter() - t0:.0f} s",
          flush=True)
    if args.save:
        np.save(args.save, jac)
    sigma = np.deg2rad(args.noise_deg)
    starts = sens.n_u + sens.n_t + np.arange(2 * truth.n)
    for i, name in enumerate(effect.coefficients[:n_true]):
        t = sens.n_u + i
        others_theta = sens.n_u + np.setdiff1d(np.arange(sens.n_t), [i])
        full = theta_bound(jac, sens, i, sigma) * 100
        known = bound(jac, t, np.concatenate([others_theta, starts]), sigma) * 100
        print(f"{name} = {truth.theta[i]:g}: Cramér–Rao sd {full:.2f}% with the control fitted, "
              f"{known:.3f}% with it known (noise {args.noise_deg}°)", flush=True)
    whole0 = sens.whole(sens.u, truth.theta) if args.check else None  # the check's reference run
    if args.rival:
        rival = sens.n_u + np.arange(n_true, sens.n_t)
        control_and_start = np.concatenate([np.arange(sens.n_u), starts])
        signal = np.zeros(jac.shape[1])
        signal[sens.n_u:sens.n_u + n_true] = truth.theta[:n_true] / sens.t_unit[:n_true]
        lam_none = noncentrality(jac, signal, control_and_start, sigma)
        lam = noncentrality(jac, signal, np.concatenate([control_and_start, rival]), sigma)
        print(f"{args.truth} against no effect, control fitted: noncentrality {lam_none:.4g} "
              f"(expected Δχ² of the best fit without it)")
        print(f"{args.truth} against {args.rival}, control fitted: noncentrality {lam:.4g}; "
              f"an efficient test prefers the truth with probability {norm.cdf(np.sqrt(lam) / 2):.3f}, "
              f"by Δχ² > 10 with {norm.cdf((lam - 10) / (2 * np.sqrt(max(lam, 1e-300)))):.3f}")
        if args.check:
            th0 = truth.theta.copy()
            th0[:n_true] = 0.0
            exact = whole0 - sens.whole(sens.u, th0)
            lin = jac @ signal
            print(f"check: the truth's signal, linearised against exact: relative difference "
                  f"{np.linalg.norm(lin - exact) / np.linalg.norm(exact):.2f}")
    if args.check:
        print(f"check: one whole run against the segments' angles: {np.abs(whole0 - chained).max():.1e} rad")
        picks = [0, sens.n_u // 3, sens.n_u - 1, sens.n_u]  # c of an early rod, two more, θ_0
        for col in picks:
            out = []
            for sign in (1.0, -1.0):
                u, th = sens.u.copy(), truth.theta.copy()
                if col < sens.n_u:
                    u[col] += sign * args.h * sens.u_unit[col]
                else:
                    th[0] += sign * args.h * sens.t_unit[0]
                out.append(sens.whole(u, th))
            direct = (out[0] - out[1]) / (2 * args.h)
            rel = np.linalg.norm(direct - jac[:, col]) / np.linalg.norm(direct)
            print(f"check: column {col}: chained against one whole run, relative difference {rel:.1e}")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
