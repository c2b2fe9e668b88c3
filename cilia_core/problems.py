"""What can be wrong with a result, said in one place so every front end says it alike.

A fit (and a diagnosis) carries ``ok`` and ``problems``: a list of :class:`Problem`, each a
stable snake_case ``kind`` and a sentence for people. ``ok`` is true only when the list is
empty. The kinds and their thresholds are documented in docs/model.md ("When a result is
flagged") and in the README; the constants below are the thresholds the checks use.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

#: Period confidence below this is flagged (the autocorrelation peak × explained variance
#: × a penalty below two beats; 0.3 is e.g. a 0.6 peak explaining half the variance).
PERIOD_MIN_CONFIDENCE = 0.3
#: A relative force residual at or above this means the model explains (almost) nothing:
#: the identified forces miss at least 80% of the RMS force the motion needs.
RESIDUAL_MAX = 0.8
#: K_mean divided by the beat's own angle variance (mean over rods of var φ_i). Above
#: this the simulated motion misses more than half the RMS motion of the beat
#: (0.25 = 0.5²): the verification failed even where it ran to the end.
K_REL_MAX = 0.25
#: Smoothing residual (data minus spline, RMS per rod) above this many degrees is more
#: than hand tracing errs (1-3°); together with OVERSMOOTH_SHARE it flags over-smoothing.
OVERSMOOTH_DEG = 3.0
#: ... and above this share of the rod's own RMS motion (so the spline removed beat).
OVERSMOOTH_SHARE = 0.3

#: A diagnosis whose held-out trajectory error (RMS angle error over the RMS motion about
#: the mean shape) is above this predicts the motion worse than the mean shape does.
HELD_OUT_MAX = 1.0

#: A calibration's null beats come from the law without the effect, run until periodic. Where
#: that beat lies further from the trace than this share of the beat's RMS motion about its
#: mean shape (RMS over every angle), the null beats are not beats like the measured one:
#: measured on a varying-stiffness null (N = 20), one hinge of the identified control's
#: free run held near 2.1 rad where the data's swings about 0: 1.5 × the motion; on the
#: matrix's smooth- and paper-law nulls the share was 0.02-0.61 (docs/model.md §5 item 7).
NULL_DISTANCE_MAX = 0.5

#: kind → what it means (one line each); docs/model.md and the README list the same.
KINDS: dict[str, str] = {
    "period_fallback": "the period is a guess (the trace is shorter than the autocorrelation "
    "needs, so one beat = the whole record)",
    "period_low_confidence": f"period confidence below {PERIOD_MIN_CONFIDENCE}",
    "units_assumed": "frame numbers without fps: times and the period are in frames",
    "verification_not_run": "no forward simulation (verify=False): K is unknown",
    "verification_failed": "the forward simulation stopped or K is not finite",
    "verification_diverged": f"K_mean above {K_REL_MAX} × the beat's angle variance",
    "residual_high": f"relative force residual ≥ {RESIDUAL_MAX}: the model explains nothing",
    "optimiser_failed": "the identification's optimiser did not report success",
    "rods_above_segments": "N above the traced segments per frame",
    "intervals_above_frames": "more control intervals L than frames per beat",
    "smoothing_at_bound": "GCV chose the smallest or largest smoothing on its grid",
    "oversmoothed": f"the spline removes more than {OVERSMOOTH_DEG:g}° and "
    f"{OVERSMOOTH_SHARE:.0%} of a rod's motion",
    "heldout_error_high": f"diagnosis: held-out trajectory error above {HELD_OUT_MAX:g} (the "
    "model predicts the motion worse than the mean shape does)",
    "forward_failed": "diagnosis: the forward simulation failed in a held-out fold of the "
    "chosen law",
    "stepwise_failed": "diagnosis: the rerun with the best effect in the model failed, so the "
    "effects it was to judge again are not judged, and not significant",
    "null_model_unlike_data": f"diagnosis: the null model that a screened effect's null beats "
    f"(or detectability's simulated beats) start from lies more than {NULL_DISTANCE_MAX:g} × the "
    "beat's RMS motion from the trace, so their p-values (or sizes) rest on beats unlike the "
    "measured one",
    "single_beat": "diagnosis: one complete beat only, so the folds are its even and odd "
    "frames and cannot show beat-to-beat differences",
}


@dataclass(frozen=True)
class Problem:
    """One reason a result should not be trusted as it stands."""

    kind: str
    message: str

    def to_json(self) -> dict[str, str]:
        return {"kind": self.kind, "message": self.message}


def problems_json(problems: Iterable[Problem]) -> list[dict[str, Any]]:
    """The list as JSON-safe dicts (the ``problems`` key of every result)."""
    return [p.to_json() for p in problems]


def problems_text(problems: Iterable[Problem], *, indent: str = "  ") -> str:
    """A "problems:" block for terminals and logs ("problems: none" when empty)."""
    items = list(problems)
    if not items:
        return "problems: none"
    return "problems:\n" + "\n".join(f"{indent}{p.kind}: {p.message}" for p in items)


def problems_cell(problems: Iterable[Problem]) -> str:
    """The kinds joined by ';' for one table cell (batch summaries)."""
    return ";".join(p.kind for p in problems)
