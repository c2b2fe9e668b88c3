"""Cilia Beat Lab numerics: the hinged-rod cilium model of Krivovichev & Tregoubov (2011).

Stages (each callable alone, each a swappable object of :mod:`cilia_core.stages`):
:func:`prepare_trace` → :class:`SplineSmoother` → :func:`forces_on_grid` →
:class:`FreeLaw` / :class:`SmoothLaw` → :class:`ForwardVerifier` → :func:`beat_error`;
:func:`fit` composes them, caching the first three per trace and N (:class:`StageCache`).

The diagnosis (:func:`diagnose` and its result types) is imported on first use: it pulls in
scipy.stats and the worker pool, which a ``cilia fit`` never needs (issue 15: the cold CLI).
"""

import importlib
import sys
import types
from typing import TYPE_CHECKING

from .chain import inertia_matrices, joint_positions, resample_chain, to_absolute, to_relative
from .effects import EFFECTS, Effect, register_effect
from .errors import CiliaInputError, CiliaWarning
from .formats import load_trace
from .forward import Control, ForwardResult, simulate, simulate_periodic
from .identify import ControlLaw, Identification, identify_free
from .inverse import InverseForces, inverse_dynamics, inverse_forces
from .laws import SmoothControl, identify_for_fit
from .period import FoldReport, PeriodEstimate, estimate_period, fold_beats
from .pipeline import FitResult, fit, fit_problems
from .smoothing import SmoothBeat, smooth_periodic
from .stages import (
    DEFAULT_CACHE,
    FitStages,
    ForwardVerifier,
    FreeLaw,
    PeriodInfo,
    PreparedTrace,
    SmoothLaw,
    SplineSmoother,
    StageCache,
    StrongForm,
    WeakForm,
    beat_error,
    forces_on_grid,
    prepare_trace,
)
from .trace import Trace, make_trace, read_angle_table

if TYPE_CHECKING:
    from .diagnose import Diagnosis, EffectScore, ErrorHistory, diagnose

#: names served by :mod:`cilia_core.diagnose`, imported when first asked for
_LAZY = ("Diagnosis", "EffectScore", "ErrorHistory", "diagnose")


class _Package(types.ModuleType):
    """Keeps ``cilia_core.diagnose`` the function once the submodule of that name is imported
    (the import system sets the package attribute to the module; the eager import rebound it)."""

    def __setattr__(self, name: str, value) -> None:
        if name == "diagnose" and isinstance(value, types.ModuleType):
            value = value.diagnose
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str):
    if name in _LAZY:
        mod = importlib.import_module(".diagnose", __name__)
        for n in _LAZY:
            globals()[n] = getattr(mod, n)
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "EFFECTS", "Diagnosis", "Effect", "EffectScore", "ErrorHistory", "SmoothControl", "diagnose",
    "register_effect",
    "CiliaInputError", "CiliaWarning", "Control", "FitResult", "FoldReport", "ForwardResult",
    "Identification", "PeriodEstimate", "SmoothBeat", "Trace", "estimate_period", "fit",
    "fold_beats", "identify_free", "inertia_matrices", "inverse_dynamics", "joint_positions",
    "load_trace", "make_trace", "read_angle_table", "resample_chain", "simulate",
    "simulate_periodic", "smooth_periodic", "to_absolute", "to_relative",
    # the stages of fit, their results and their cache
    "DEFAULT_CACHE", "ControlLaw", "FitStages", "ForwardVerifier", "FreeLaw", "InverseForces",
    "PeriodInfo", "PreparedTrace", "SmoothLaw", "SplineSmoother", "StageCache", "StrongForm",
    "WeakForm", "beat_error", "fit_problems", "forces_on_grid", "identify_for_fit",
    "inverse_forces", "prepare_trace",
]
