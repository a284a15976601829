"""Load, override and validate configuration files."""

from __future__ import annotations

from typing import Any

__all__ = ["Config", "DEFAULT_CONFIG", "load", "load_section"]


def __getattr__(name: str) -> Any:
    # Lazy, so that a section module (model, estimator, ...) can import config.typed
    # without first importing the schema that imports it back (a circular import).
    if name == "Config":
        from pneuservo.config.schema import Config

        return Config
    if name in ("DEFAULT_CONFIG", "load", "load_section"):
        from pneuservo.config import loader

        return getattr(loader, name)
    raise AttributeError(f"module 'pneuservo.config' has no attribute {name!r}")
