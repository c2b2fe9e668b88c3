"""``njit`` from numba, or a no-op decorator where numba is missing (one place for both kernels)."""

from __future__ import annotations

try:  # numba is a declared dependency, but the numerics never require it
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is absent
    HAVE_NUMBA = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        def wrap(f):
            return f

        return wrap if not args or not callable(args[0]) else args[0]


__all__ = ["HAVE_NUMBA", "njit"]
