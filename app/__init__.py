"""Cilia Beat Lab in the browser: a Viser app over ``cilia_core`` (no numerics here)."""

from __future__ import annotations

from .server import CiliaApp, serve

__all__ = ["CiliaApp", "serve"]
