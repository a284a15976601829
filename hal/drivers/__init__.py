"""Link drivers, by name: each is imported only when chosen (python-can's interface registry style).

``open_link(rig_cfg, role)`` opens the driver named by ``rig_cfg.backend``. A driver is a
``hal.link.Link`` subclass with a ``from_config(rig_cfg, role)`` classmethod.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from hal.config import RigConfig
from hal.link import Link, Role
from pneuservo.errors import RigError

if TYPE_CHECKING:
    from pneuservo.config.schema import Config

DRIVERS: dict[str, str] = {
    "can": "hal.drivers.can_link:CanLink",
    "serial": "hal.drivers.serial_link:SerialLink",
    "sim": "hal.drivers.inproc:InprocLink",
}


def driver_class(name: str) -> type[Link]:
    """The Link class registered under ``name`` (imports its module)."""
    try:
        target = DRIVERS[name]
    except KeyError:
        raise RigError(f"rig.backend: no link driver {name!r} (known: {', '.join(sorted(DRIVERS))})") from None
    module, _, cls = target.partition(":")
    return getattr(importlib.import_module(module), cls)


def open_link(cfg: "Config | RigConfig", role: Role = "pc") -> Link:
    """Open the link of ``rig.backend`` for ``role``: 'pc' sends commands and receives sensor
    frames, 'dsp' (the emulated DSP) the reverse. Given the whole Config, the in-process
    backend simulates its ``simulator`` section; given the rig section alone, the defaults."""
    if isinstance(cfg, RigConfig):
        return driver_class(cfg.backend).from_config(cfg, role)
    return driver_class(cfg.rig.backend).from_config(cfg.rig, role, cfg)
