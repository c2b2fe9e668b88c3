"""The diagnosis matrix with a functional per law family: an experiment, not the shipped default.

``bench_diagnose.py`` with every smooth law (the c(t) law's included) identified in the
pointwise form and every free law in the weak form, as the README's *A law with its
stiffness varying* proposes; ``cilia diagnose`` itself has no such option. It patches
``identify_control`` (the diagnosis's, the calibration's null beats') before the worker
processes fork, then runs ``bench_diagnose.main()`` with the same arguments, e.g.

    python benchmarks/bench_functional_per_family.py --rods 20 --draws 5 --c-harmonics 1 \\
        --cache DIR --csv out/perfamily_ct.csv

The worker processes must fork (a script on Linux does): under a fork server the patch
would not reach them.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cilia_core.calibrate as calibrate  # noqa: E402
import cilia_core.trajectory as trajectory  # noqa: E402

_identify_control = trajectory.identify_control


def per_family(fold, spec, *args, functional="weak", **kw):
    """identify_control with the smooth laws pointwise, the free laws as asked (weak)."""
    return _identify_control(fold, spec, *args,
                             functional="strong" if spec.law == "smooth" else functional, **kw)


if __name__ == "__main__":
    trajectory.identify_control = per_family
    calibrate.identify_control = per_family
    import bench_diagnose  # noqa: E402

    bench_diagnose.main()
