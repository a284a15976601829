"""YAML files and ``--set key.path=value`` overrides into a validated ``Config``."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Iterable, TypeVar

import yaml

from pneuservo.config.schema import Config
from pneuservo.config.typed import BuildError, build
from pneuservo.errors import ConfigError
from pneuservo.files import FileRefused, read_regular

T = TypeVar("T")

MAX_CONFIG = 1 << 20  # bytes: a config or axis file beyond this is refused unread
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
        text = read_regular(path, MAX_CONFIG)
    except FileRefused as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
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


# Keys that moved: one line saying where (the old key is refused, never half-read).
MOVED = {
    ("plant_model",): "moved to axis: identified A B C K1 K2 are axis.coefficients, the physical parameters "
                      "axis.cylinder, axis.K_v, axis.p10, axis.K_Ca, axis.K_Cb, axis.T0, axis.R, axis.k",
    ("estimator", "pressure", "K_v"): "moved to axis.K_v (the axis model every estimator uses)",
    ("estimator", "pressure", "coulomb"): "moved to axis.coulomb (the axis model every estimator uses)",
}


def _refuse_moved(data: dict, source: str) -> None:
    for keys, why in MOVED.items():
        node: Any = data
        for key in keys:
            node = node.get(key, _MISSING) if isinstance(node, dict) else _MISSING
        if node is not _MISSING:
            raise ConfigError(f"{source}: {'.'.join(keys)}: {why}")


_MISSING = object()


def _merge(base: dict, top: dict) -> dict:
    """``top`` over ``base``, mappings merged key by key."""
    out = dict(base)
    for key, value in top.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def read_axis_file(path: Path) -> dict:
    """The ``axis`` mapping of an axis file: a config fragment ``axis: {...}`` (what
    ``identify --out`` writes), checked on its own so that its errors name it."""
    from pneuservo.axis import AxisModel

    frag = read_yaml(path)
    if not isinstance(frag, dict) or set(frag) != {"axis"} or not isinstance(frag["axis"], dict):
        raise ConfigError(f"{path}: must hold one section, axis: {{...}} (what pneuservo identify --out writes)")
    if "file" in frag["axis"]:
        raise ConfigError(f"{path}: axis.file: an axis file cannot name another")
    load_section(AxisModel, frag["axis"], str(path), "axis")
    return frag["axis"]


def _axis_file(data: dict, file: Path) -> None:
    """Fill the axis section from ``axis.file`` (relative to the config file), in place: the
    keys the config gives besides ``file`` win over the file's."""
    section = data.get("axis")
    if not isinstance(section, dict) or section.get("file") is None:
        return
    name = section["file"]
    if not isinstance(name, str):
        raise ConfigError(f"{file}: axis.file: must be a path, got {name!r}")
    path = Path(name) if Path(name).is_absolute() else file.parent / name
    frag = read_axis_file(path)
    data["axis"] = {**_merge(frag, {k: v for k, v in section.items() if k != "file"}), "file": str(path)}


def with_axis_file(cfg: Config, path: str | Path) -> Config:
    """``cfg`` with the axis file at ``path`` over its axis model (``tune``/``bode --model``)."""
    from dataclasses import replace

    from pneuservo.axis import AxisModel
    from pneuservo.config.typed import to_dict

    frag = read_axis_file(Path(path))
    axis = load_section(AxisModel, {**_merge(to_dict(cfg.axis), frag), "file": str(path)}, str(path), "axis")
    return replace(cfg, axis=axis)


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
    _refuse_moved(data, source)
    _axis_file(data, file)
    return load_section(Config, data, source)
