"""YAML files and ``--set key.path=value`` overrides into a validated ``Config``."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Iterable, TypeVar

import yaml

from pneuservo.config.schema import Config
from pneuservo.config.typed import BuildError, build
from pneuservo.errors import ConfigError

T = TypeVar("T")

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "data" / "default.yaml"


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads 3e5 and 3.0e5 as floats, as YAML 1.2 does (1.1 makes them strings)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


def parse_yaml(text: str) -> Any:
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass


def read_yaml(path: Path) -> Any:
    """Parse one YAML file, or raise a one-line ConfigError naming it."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        return parse_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}:{where}: invalid YAML: {problem}") from None


def apply_override(data: dict, item: str) -> None:
    """Apply one ``key.path=value`` (value in YAML syntax) to the raw data, in place."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {item}: expected key.path=value")
    try:
        value = parse_yaml(raw)
    except yaml.YAMLError:
        raise ConfigError(f"--set {item}: value is not valid YAML") from None
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        elif not isinstance(child, dict):
            raise ConfigError(f"--set {item}: {part} is not a section")
        node = child
    node[parts[-1]] = value


def load_section(cls: type[T], data: Any, source: str, path: str = "") -> T:
    """Build any section from raw data, raising a ConfigError that names the source."""
    try:
        return build(cls, data, path)
    except BuildError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load(path: str | Path | None = None, overrides: Iterable[str] = ()) -> Config:
    """Load a config file (default: the packaged default), apply overrides, validate all.

    Nothing is half-applied: the result is a new frozen Config or a ConfigError.
    """
    file = Path(path) if path is not None else DEFAULT_CONFIG
    data = read_yaml(file)
    if data is None:  # on a service an empty file is a truncated write far more often than a wish
        raise ConfigError(f"{file}: no settings (empty, or only comments): refused as a likely truncated write; {{}} means all defaults")
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: top level must be a mapping of sections, got {type(data).__name__}")
    overrides = list(overrides)
    for item in overrides:
        apply_override(data, item)
    source = str(file) + (" (with --set)" if overrides else "")
    return load_section(Config, data, source)
