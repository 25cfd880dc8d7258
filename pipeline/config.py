"""Profiles: typed, frozen parameter sections loaded from ``configs/<profile>.toml``.

A profile is a TOML file with one table per section (``[synth_data]``, ``[dataset]``, ...). Each
section is declared once, as a frozen dataclass with annotated fields and *no defaults*: the values
live in the profile, so there is exactly one place where a number is written. ``tiny.toml`` and
``paper.toml`` start with ``extends = "demo"`` and override what differs.

``--set section.key=value`` overrides one value; the value is parsed as a TOML literal
(``3``, ``0.5``, ``true``, ``"text"``, ``[1, 2]``) and, when that fails, taken as a bare string, so
``dataset.root=/data/kitti/object`` works without quotes. Every value is checked against the
declared type; an unknown section or key is an error that names it and lists the valid ones.
"""
from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Mapping

CONFIGS_DIR = Path(__file__).resolve().parent.parent / "configs"


class ConfigError(ValueError):
    """A profile or override that does not match the declared parameters."""


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def coerce_value(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and return it in canonical form.

    ints are accepted for floats (TOML writes ``1`` for ``1.0``); lists become tuples so that params
    stay hashable and frozen. Anything else that does not match raises ConfigError naming ``where``.
    """
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for option in typing.get_args(tp):
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return coerce_value(value, option, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        for option in allowed:  # type-exact: True is not 1, and 1 becomes the declared 1.0
            if type(option) is type(value) and option == value:
                return option
            if type(option) is float and type(value) is int and option == value:
                return option
        raise ConfigError(f"{where}: expected one of {list(allowed)}, got {value!r}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce_value(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(coerce_value(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        elem = args[0] if args else Any
        return tuple(coerce_value(v, elem, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected a boolean (true/false), got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported parameter type {_type_name(tp)}")


def build_params(cls: type, values: Mapping[str, Any], section: str) -> Any:
    """Instantiate the frozen dataclass ``cls`` from ``values``, checking names and types."""
    hints = typing.get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown key {section}.{unknown[0]}; valid keys of [{section}]: {', '.join(fields)}"
        )
    missing = [f for f in fields if f not in values]
    if missing:
        raise ConfigError(f"[{section}] is missing key(s) {', '.join(missing)}")
    def plain(value: Any, tp: Any) -> Any:
        if isinstance(value, RawText):
            return value.text if tp is str else value.value
        return value

    kwargs = {f: coerce_value(plain(values[f], hints[f]), hints[f], f"{section}.{f}") for f in fields}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:  # __post_init__ range checks
        raise ConfigError(f"[{section}]: {err}") from err


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"section.key=value"`` -> (section, key, value parsed as a TOML literal or a bare string).

    The raw text stays available as ``RawText`` so that a key declared as a string gets exactly
    what was typed (``dataset.root=2024-01-01`` is a folder name, not a TOML date)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    lhs, raw = text.split("=", 1)
    lhs = lhs.strip()
    if lhs.count(".") != 1 or not all(lhs.split(".")):
        raise ConfigError(f"override {text!r}: the left side must be section.key")
    section, key = lhs.split(".")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    if not isinstance(value, str):
        value = RawText(value, raw.strip())
    return section, key, value


@dataclasses.dataclass(frozen=True)
class RawText:
    """An override value parsed as TOML, with the text it came from."""

    value: Any
    text: str


def _read_profile(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, dict[str, Any]]:
    if path in seen:
        raise ConfigError(f"{path}: 'extends' cycle through {', '.join(map(str, seen))}")
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"profile file {path} does not exist") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: {err}") from None
    base_name = data.pop("extends", None)
    merged: dict[str, dict[str, Any]] = {}
    if base_name is not None:
        merged = _read_profile(_resolve_base(str(base_name), path.parent), seen + (path,))
    for section, table in data.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: top-level key {section!r} must be a [section] table")
        merged.setdefault(section, {}).update(table)
    return merged


def _resolve_base(name: str, here: Path) -> Path:
    """``extends``: a path relative to the extending file, or a profile name found beside it or
    among the shipped profiles (so a user's own profile can say ``extends = "demo"``)."""
    if name.endswith(".toml") or "/" in name:
        return (here / name).resolve()
    local = here / f"{name}.toml"
    return local if local.is_file() else CONFIGS_DIR / f"{name}.toml"


def resolve_profile_path(profile: str, configs_dir: Path = CONFIGS_DIR) -> Path:
    """A profile name (``demo``) or a path to a TOML file."""
    if profile.endswith(".toml") or "/" in profile:
        return Path(profile).resolve()
    return configs_dir / f"{profile}.toml"


@dataclasses.dataclass(frozen=True)
class Config:
    """A loaded profile: one params object per section."""

    profile: str
    sections: Mapping[str, Any]

    def __getitem__(self, section: str) -> Any:
        return self.sections[section]

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {name: params_to_dict(p) for name, p in self.sections.items()}


def params_to_dict(params: Any) -> dict[str, Any]:
    """JSON-ready dict of a params dataclass (tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(params)))


def load_config(
    profile: str,
    overrides: typing.Sequence[str],
    schema: Mapping[str, type],
    configs_dir: Path = CONFIGS_DIR,
) -> Config:
    """Load ``profile``, apply ``overrides`` and type-check every section against ``schema``."""
    raw = _read_profile(resolve_profile_path(profile, configs_dir))
    unknown = sorted(set(raw) - set(schema))
    if unknown:
        raise ConfigError(
            f"profile {profile!r}: unknown section [{unknown[0]}]; valid sections: {', '.join(sorted(schema))}"
        )
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in schema:
            raise ConfigError(
                f"override {text!r}: unknown section {section!r}; valid sections: {', '.join(sorted(schema))}"
            )
        raw.setdefault(section, {})[key] = value
    sections = {name: build_params(cls, raw.get(name, {}), name) for name, cls in schema.items()}
    return Config(profile=profile, sections=sections)
