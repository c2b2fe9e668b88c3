"""Beats whose truth is known: the chain run forward under a chosen control.

Tests and the sample-data scripts use these. The generator runs whole cycles until two
successive cycles differ by less than ``tol`` rad, so the beat is truly periodic.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .chain import to_relative
from .effects import make_effect
from .errors import CiliaInputError
from .forward import Control, ExtraForce, simulate_periodic
from .laws import SmoothControl, harmonic_basis, travelling_wave_control
from .trace import Trace, make_trace


@dataclass(frozen=True)
class SyntheticBeat:
    """A generated trace with the control (and extra forces) that made it."""

    trace: Trace
    control: Control
    damping: float
    cycles: int  # cycles run until periodic
    phi_clean: np.ndarray  # (frames, N) noise-free angles
    reset_interval: np.ndarray  # (N,) interval holding each ψ_i maximum


def travelling_bend_control(
    n_rods: int,
    n_intervals: int,
    *,
    base_amplitude: float = 0.9,
    bend_amplitude: float = 0.06,
    lag: float = 0.03,
    c_min: float = 5.0e4,
    c_rise: float = 1.0,
    reset: np.ndarray | None = None,
) -> Control:
    """A two-stroke control: the base swings, a bend travels tipward with phase ``lag``/rod.

    Stiffness rises by the factor (1 + c_rise) through each rod's cycle, starting at its
    ``reset`` interval (default: where its ψ⁰ peaks), so it obeys the paper's eq. 7 chain.
    """
    s = (np.arange(n_intervals) + 0.5) / n_intervals
    k = np.arange(n_rods)
    # a fast effective stroke: skewed phase map, then the recovery bend
    skew = s + 0.18 * np.sin(2 * np.pi * s)
    psi0 = np.empty((n_intervals, n_rods))
    psi0[:, 0] = base_amplitude * np.cos(2 * np.pi * skew)
    psi0[:, 1:] = bend_amplitude * np.cos(2 * np.pi * (skew[:, None] - lag * k[None, 1:]))
    if reset is None:  # ψ_i peaks as the interval of highest ψ⁰_i ends
        reset = (np.argmax(psi0, axis=0) + 1) % n_intervals
    ramp = np.empty((n_intervals, n_rods))
    for i in range(n_rods):
        order = np.roll(np.arange(n_intervals), -int(reset[i]))
        ramp[order, i] = np.linspace(0.0, 1.0, n_intervals)
    c = c_min * (1.0 + c_rise * ramp)
    return Control(c=c, psi0=psi0)


def two_position_control(
    n_rods: int,
    n_intervals: int = 10,
    *,
    position_1: tuple[float, float] = (0.8, 1.0),
    position_2: tuple[float, float] = (-0.9, -1.0),
    effective: float = 0.3,
    start: float = 0.1,
    lag: float = 0.1,
    c_low: float = 2.0e4,
    c_high: float = 4.0e4,
    relaxed: float = 0.2,
) -> Control:
    """The paper's two-equilibrium hypothesis: each hinge flips between two equilibria.

    Rod i holds equilibrium I (``position_1``: base, other hinges) from phase
    ``start + i·lag`` for a fraction ``effective`` of the cycle, then equilibrium II. Its
    stiffness drops to ``c_low`` when it leaves I (where ψ_i peaks), and rises to
    ``c_high`` a fraction ``relaxed`` of the cycle later. Controls change only at a few
    boundaries, so most intervals are far from any switch.

    The defaults (a short effective stroke, large hinge swings, stiffness that relaxes
    slowly against b = 5000) keep every rod moving in most intervals, so that c is
    determined by the data there: where ψ has settled on ψ⁰, the data cannot tell c.
    ``scripts/noise_recovery.py`` measures the recovery under noise.
    """
    lsz = n_intervals
    c = np.empty((lsz, n_rods))
    psi0 = np.empty((lsz, n_rods))
    for i in range(n_rods):
        k0 = int(round((start + i * lag) * lsz))
        k1 = k0 + int(round(effective * lsz))
        k2 = k1 + int(round(relaxed * lsz))
        idx = np.arange(lsz)
        in_one = ((idx - k0) % lsz) < (k1 - k0)
        low = ((idx - k1) % lsz) < (k2 - k1)
        j = 0 if i == 0 else 1
        psi0[:, i] = np.where(in_one, position_1[j], position_2[j])
        c[:, i] = np.where(low, c_low, c_high)
    return Control(c=c, psi0=psi0)


def generate_beat(
    control: Control,
    *,
    damping: float = 5000.0,
    extras: Sequence[ExtraForce] = (),
    frames_per_beat: int = 100,
    n_beats: int = 1,
    period_s: float = 0.04,
    noise_deg: float = 0.0,
    seed: int = 0,
    tol: float = 1e-5,
    phi_start: np.ndarray | None = None,
    phase_offset: float = 0.0,
) -> SyntheticBeat:
    """Run ``control`` until periodic, then sample ``n_beats`` beats with angle noise.

    ``phase_offset`` starts the recording that far into the control's cycle, so that the
    trace's phase origin (its first frame) is not the control's own switch grid.
    """
    from .forward import simulate

    phi0 = np.cumsum(control.psi0[0]) if phi_start is None else phi_start
    # the cycles to periodicity by the fastest accurate path (compiled BDF3 for the base
    # model), then one tight Radau run for the frames
    base = not extras and getattr(control, "at", None) is None
    res, cycles = simulate_periodic(
        control, damping=damping, phi0=phi0, extras=extras, tol=tol,
        n_eval=max(frames_per_beat, 200), method="BDF3" if base else "BDF",
    )
    # resample the periodic cycle at the frame phases via a second, exact run
    frames = frames_per_beat * n_beats
    off = float(np.mod(phase_offset, 1.0))
    ph = off + np.arange(frames) / frames_per_beat
    fw = simulate(
        control, damping=damping, phi0=res.phi[0], dphi0=res.dphi[0], t_span=(0.0, n_beats + 1),
        t_eval=ph, extras=extras, method="Radau", rtol=1e-8, atol=1e-10,
        aux0=res.aux[0] if res.aux.size else None,
    )
    clean = fw.phi
    rng = np.random.default_rng(seed)
    noisy = clean + np.deg2rad(noise_deg) * rng.standard_normal(clean.shape)
    trace = make_trace(
        (ph - off) * period_s, noisy, period=period_s, source="synthetic",
        meta={"generator": "cilia_core.synthetic", "noise_deg": noise_deg, "cycles": cycles,
              "phase_offset": off},
    )
    m = res.phi.shape[0]
    reset = (np.argmax(to_relative(res.phi), axis=0) * control.n_intervals) // m
    return SyntheticBeat(
        trace=trace, control=control, damping=damping, cycles=cycles, phi_clean=clean,
        reset_interval=reset,
    )


def shape_kept_control(
    control: SmoothControl,
    extras: Sequence[ExtraForce],
    *,
    damping: float = 5000.0,
    n_harmonics: int | None = None,
    n_samples: int = 400,
) -> SmoothControl:
    """A smooth control that, with ``extras`` acting, beats as near ``control``'s beat as it can.

    For the question a detectability limit answers, "if this very beat carried the
    effect": the motor must then have supplied the effect's force too. Along the
    effect-free periodic motion the control's force d(t) = cψ⁰(t) becomes
    d(t) − Q^rel_extra(φ, φ̇) (inverse dynamics on the known motion, not an identification
    from data), kept to ``n_harmonics`` harmonics (default: the control's own, its class).
    With many harmonics the beat is the same (a dataset no test could tell apart); within
    the class it is the nearest that class allows. Stiffness is unchanged. Instantaneous
    extras only.
    """
    if not isinstance(control, SmoothControl):
        raise CiliaInputError("shape_kept_control needs a smooth control (constant stiffness)")
    phi0 = np.cumsum(control.psi0_at(np.zeros(1))[0])
    res, _ = simulate_periodic(control, damping=damping, phi0=phi0, n_eval=n_samples,
                               method="BDF3", tol=1e-7)
    q = np.zeros_like(res.phi)
    for ex in extras:
        q += np.array([ex.q_rel(p, v) for p, v in zip(res.phi, res.dphi, strict=True)])
    d = control.d_at(res.t) - q
    basis = harmonic_basis(res.t, control.n_harmonics if n_harmonics is None else n_harmonics)
    coef = np.linalg.lstsq(basis, d, rcond=None)[0]
    return SmoothControl.build(control.stiffness, coef, n_intervals=control.n_intervals)


def _with_reset(control: Control, reset: np.ndarray) -> Control:
    """Rotate each rod's stiffness pattern so its drop falls at interval ``reset[i]``."""
    c = control.c.copy()
    for i in range(c.shape[1]):
        drop = int(np.argmin(c[:, i] - np.roll(c[:, i], 1)))  # where c falls
        c[:, i] = np.roll(c[:, i], int(reset[i]) - drop)
    return Control(c=c, psi0=control.psi0)


def base_model_beat(
    n_rods: int = 5,
    n_intervals: int = 10,
    *,
    frames_per_beat: int = 100,
    n_beats: int = 1,
    noise_deg: float = 0.0,
    seed: int = 0,
    damping: float = 5000.0,
    **control_kw,
) -> SyntheticBeat:
    """A base-model beat that obeys eq. 7: each c_i drops where ψ_i truly peaks.

    Starts from :func:`two_position_control`, then moves each rod's stiffness drop to
    the interval boundary nearest its ψ_i maximum and re-runs, until they agree.
    """
    ctl = two_position_control(n_rods, n_intervals, **control_kw)
    beat = generate_beat(ctl, damping=damping, frames_per_beat=frames_per_beat)
    for _ in range(6):
        psi = to_relative(beat.phi_clean)
        peak = np.argmax(psi, axis=0) / frames_per_beat  # phase of each ψ_i maximum
        reset = np.round(peak * n_intervals).astype(int) % n_intervals
        new = _with_reset(beat.control, reset)
        if np.array_equal(new.c, beat.control.c):
            break
        beat = generate_beat(
            new, damping=damping, frames_per_beat=frames_per_beat, phi_start=beat.phi_clean[0]
        )
    else:
        raise RuntimeError("stiffness resets did not settle on the ψ maxima")
    return generate_beat(
        beat.control, damping=damping, frames_per_beat=frames_per_beat, n_beats=n_beats,
        noise_deg=noise_deg, seed=seed, phi_start=beat.phi_clean[0],
    )


@dataclass(frozen=True)
class VaryingStiffnessControl(Control):
    """Stiffness and equilibria both smooth in time: c_i(t) = c̄_i (1 + a sin 2π(t − τ_i)),
    ψ⁰_i(t) a harmonic series. A control class that neither of the diagnosis's law
    families holds (the smooth law keeps c_i constant, the free law holds both piecewise
    constant), for testing the diagnosis outside its own assumptions. ``c``/``psi0`` hold
    samples at interval midpoints, for display; the forward run uses :meth:`at`.
    """

    c_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,)
    c_swing: float = 0.0  # a: the stiffness's relative swing, < 1
    c_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) τ_i, in cycles
    psi0_coef: np.ndarray = field(default_factory=lambda: np.zeros((1, 0)))  # (2M+1, N)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        c, psi0 = _stiffness_wave(np.array([t]), self.c_mean, self.c_swing, self.c_phase,
                                  self.psi0_coef)
        return c[0], psi0[0]


def _stiffness_wave(t: np.ndarray, c_mean: np.ndarray, swing: float, phase: np.ndarray,
                    psi0_coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """c(t) and ψ⁰(t) of a :class:`VaryingStiffnessControl` at phases ``t``, each (len(t), N)."""
    c = c_mean * (1.0 + swing * np.sin(2 * np.pi * (t[:, None] - phase[None, :])))
    return c, harmonic_basis(t, (psi0_coef.shape[0] - 1) // 2) @ psi0_coef


def varying_stiffness_control(
    n_rods: int,
    *,
    stiffness: float = 5.0e4,
    swing: float = 0.4,
    stiffness_lag: float = 0.05,
    third_harmonic: float = 0.15,
    bend_amplitude: float = 0.3,
    lag: float = 0.04,
    n_intervals: int = 50,
) -> VaryingStiffnessControl:
    """:func:`~cilia_core.laws.travelling_wave_control`'s equilibria (its ``bend_amplitude``
    and ``lag``) with a third harmonic (``third_harmonic`` × the bend, lagging as the others
    do) and a stiffness wave of relative ``swing`` that travels tipward by
    ``stiffness_lag`` cycles per rod."""
    if not 0 <= swing < 1:
        raise CiliaInputError(f"the stiffness swing must be in [0, 1), got {swing}")
    base = travelling_wave_control(n_rods, n_harmonics=2, bend_amplitude=bend_amplitude, lag=lag)
    coef = np.zeros((7, n_rods))
    coef[:5] = base.d_coef / base.stiffness[None, :]
    ph = 2 * np.pi * lag * np.arange(n_rods)
    amp = third_harmonic * bend_amplitude
    coef[5, 1:], coef[6, 1:] = amp * np.cos(3 * ph[1:]), amp * np.sin(3 * ph[1:])
    c_mean, phase = np.full(n_rods, float(stiffness)), 0.15 + stiffness_lag * np.arange(n_rods)
    c, psi0 = _stiffness_wave((np.arange(n_intervals) + 0.5) / n_intervals, c_mean, float(swing),
                              phase, coef)
    return VaryingStiffnessControl(c=c, psi0=psi0, c_mean=c_mean, c_swing=float(swing),
                                   c_phase=phase, psi0_coef=coef)


def paper_law_control(
    n_rods: int = 20,
    n_intervals: int = 10,
    *,
    extras: Sequence[ExtraForce] = (),
    damping: float = 5000.0,
    **control_kw,
) -> tuple[Control, SyntheticBeat]:
    """The paper's law: :func:`travelling_bend_control` with each rod's chain reset at its ψ peak.

    One correction pass: a 200-frame run of the uncorrected control shows where each ψ_i
    truly peaks, and each rod's stiffness chain is rotated to reset there. Returns the
    corrected control and that first run (its state is a good start for the next).
    """
    ctl = travelling_bend_control(n_rods, n_intervals, **control_kw)
    beat = generate_beat(ctl, damping=damping, extras=extras, frames_per_beat=200)
    psi = to_relative(beat.phi_clean)
    reset = (np.argmax(psi, axis=0) * n_intervals) // psi.shape[0]
    return _with_reset(ctl, reset), beat


def paper_law_beat(
    n_rods: int = 20,
    n_intervals: int = 10,
    *,
    extras: Sequence[ExtraForce] = (),
    frames_per_beat: int = 100,
    n_beats: int = 3,
    noise_deg: float = 0.1,
    seed: int = 0,
    damping: float = 5000.0,
    period_s: float = 0.04,
    phase_offset: float = 0.37,
    **control_kw,
) -> SyntheticBeat:
    """A beat of the paper's own law: c and ψ⁰ piecewise constant, per-rod stiffness waves.

    :func:`paper_law_control` (each rod's stiffness chain reset where its ψ_i truly
    peaks), plus optional hidden ``extras``. The recording starts ``phase_offset`` into
    the control's cycle, so the switch grid is not the analysis grid.
    """
    ctl, beat = paper_law_control(n_rods, n_intervals, extras=extras, damping=damping,
                                  **control_kw)
    return generate_beat(
        ctl, damping=damping, extras=extras, frames_per_beat=frames_per_beat, n_beats=n_beats,
        noise_deg=noise_deg, seed=seed, phi_start=beat.phi_clean[0], period_s=period_s,
        phase_offset=phase_offset,
    )


HIDDEN_EFFECTS: dict[str, dict[str, float]] = {
    "fluid_drag": {"xi_t": 10.0, "xi_n": 20.0},
    "quadratic_damping": {"b2": 250.0},
    "cubic_stiffness": {"k3": 1.5e4},
}


def hidden_effect_beat(
    effect: str | None,
    coefficients: dict[str, float] | None = None,
    *,
    n_rods: int = 8,
    frames_per_beat: int = 100,
    n_beats: int = 3,
    noise_deg: float = 0.15,
    seed: int = 1,
    damping: float = 5000.0,
    period_s: float = 0.04,
):
    """A periodic beat of the smooth law plus one hidden effect (``None``: no effect).

    Uses :func:`synthetic.generate_beat`, which runs cycles until two successive ones
    differ by less than 1e-5 rad. Returns the ``SyntheticBeat``.
    """
    extras = []
    if effect is not None:
        e = make_effect(effect)
        coef = HIDDEN_EFFECTS.get(e.name) if coefficients is None else coefficients
        if coef is None:
            raise CiliaInputError(f"give coefficients for the hidden effect {e.name!r}")
        extras = [e.bind(coef, n_rods=n_rods)]
    return generate_beat(
        travelling_wave_control(n_rods), damping=damping, extras=extras,
        frames_per_beat=frames_per_beat, n_beats=n_beats, period_s=period_s,
        noise_deg=noise_deg, seed=seed,
    )
