"""Load, override and validate configuration files."""

from pneuservo.config.loader import DEFAULT_CONFIG, load, load_section
from pneuservo.config.schema import Config

__all__ = ["Config", "DEFAULT_CONFIG", "load", "load_section"]
