"""The control laws behind one interface, and a registry kind -> 'module:Class'.

A law's module is imported only when that law is chosen, so an optional one (and its
dependencies) costs nothing until used.
"""

from __future__ import annotations

import importlib
import inspect
from typing import TYPE_CHECKING

from pneuservo.control.base import Controller, OutputLimits, Reference

if TYPE_CHECKING:
    from pneuservo.config.schema import Config

REGISTRY: dict[str, str] = {
    "pid": "pneuservo.control.pid:PID",
    "dsc": "pneuservo.control.dsc:DSC",
    "mdsc": "pneuservo.control.mdsc:MDSC",
    "ffopid": "pneuservo.control.ffopid:FFOPID",
}

# Laws that need the model (A, B, C, K1); the others are built from (gains, limits).
MODEL_BASED = frozenset({"dsc", "mdsc"})


def controller_class(kind: str) -> type[Controller]:
    """Import and return the class registered for ``kind``."""
    try:
        target = REGISTRY[kind]
    except KeyError:
        raise ValueError(f"unknown controller kind {kind!r} (known: {', '.join(REGISTRY)})") from None
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def make_controller(cfg: "Config", kind: str | None = None, dt: float | None = None) -> Controller:
    """Build the controller ``kind`` (default: cfg.controller.kind) from the config: the
    model-based laws take their A, B, C, K1 from the axis model (cfg.axis.linear()).

    ``dt`` (default cfg.loop.period) is passed to laws whose constructor takes it (a
    discretised fractional-order filter does); the others get the period at each update.
    """
    kind = kind or cfg.controller.kind
    cls = controller_class(kind)
    gains = cfg.controller.gains(kind)
    limits = cfg.controller.limits
    args: tuple = (cfg.axis.linear(), gains, limits) if kind in MODEL_BASED else (gains, limits)
    if "dt" in inspect.signature(cls).parameters:
        return cls(*args, dt=cfg.loop.period if dt is None else dt)
    return cls(*args)


__all__ = ["Controller", "OutputLimits", "Reference", "REGISTRY", "controller_class", "make_controller"]
