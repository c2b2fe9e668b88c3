"""Cilia Beat Lab numerics: the hinged-rod cilium model of Krivovichev & Tregoubov (2011).

Stages (each callable alone): :func:`smooth_periodic` → :func:`inverse_dynamics` →
:func:`identify_free` → :func:`simulate`; :func:`fit` composes them.
"""

from .chain import inertia_matrices, joint_positions, resample_chain, to_absolute, to_relative
from .diagnose import Diagnosis, EffectScore, ErrorHistory, diagnose
from .effects import EFFECTS, Effect, register_effect
from .errors import CiliaInputError, CiliaWarning
from .formats import load_trace
from .forward import Control, ForwardResult, simulate, simulate_periodic
from .identify import Identification, identify_free
from .inverse import inverse_dynamics
from .laws import SmoothControl
from .period import FoldReport, PeriodEstimate, estimate_period, fold_beats
from .pipeline import FitResult, fit
from .smoothing import SmoothBeat, smooth_periodic
from .trace import Trace, make_trace, read_angle_table

__all__ = [
    "EFFECTS", "Diagnosis", "Effect", "EffectScore", "ErrorHistory", "SmoothControl", "diagnose",
    "register_effect",
    "CiliaInputError", "CiliaWarning", "Control", "FitResult", "FoldReport", "ForwardResult",
    "Identification", "PeriodEstimate", "SmoothBeat", "Trace", "estimate_period", "fit",
    "fold_beats", "identify_free", "inertia_matrices", "inverse_dynamics", "joint_positions",
    "load_trace", "make_trace", "read_angle_table", "resample_chain", "simulate",
    "simulate_periodic", "smooth_periodic", "to_absolute", "to_relative",
]
