"""Loading configs: a built-in name or a YAML file, its bases and ``--set`` overrides, to a :class:`Config`.

Unknown keys, wrong types and missing keys are errors naming the source and the key path, e.g.
``vod.yaml: data.point_range_m[2]: expected a number, got 'abc'``. Float fields also accept
``pi``, ``pi/N``, ``K*pi``, ``K*pi/N`` (matched by a regular expression, never evaluated) and
exponent strings such as ``1e-3`` (which PyYAML reads as a str). See docs/config.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import yaml

from mvfan.config.convert import apply_override, section_keys, to_dataclass, to_plain
from mvfan.config.files import ConfigSource, commented_dump, read_config_source, resolve_config_path
from mvfan.config.schema import Config
from mvfan.errors import ConfigError, PathLike

__all__ = [
    "builtin_config_summary", "commented_config", "config_differences", "config_from_dict", "config_to_dict", "dump_config",
    "load_config", "save_config",
]


def builtin_config_summary(name: str) -> str:
    """The first comment line of a built-in config: what it is for."""
    for line in resolve_config_path(name).read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def config_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Config:
    """Build and validate a :class:`Config` from a plain mapping; errors name ``source``."""
    try:
        return to_dataclass(Config, data, "", source)
    except OverflowError:  # an integer given for a float field and too big for one (YAML ints are unbounded)
        where = _huge_int_path(data, "")
        raise ConfigError(f"{source}: {where}: expected a number within the float range (about 1.8e308)") from None


def _huge_int_path(value: Any, path: str) -> Optional[str]:
    """Key path of the first integer in ``value`` that does not fit a float, or None."""
    if isinstance(value, int) and not isinstance(value, bool):
        try:
            float(value)
        except OverflowError:
            return path or "<top level>"
        return None
    items = value.items() if isinstance(value, Mapping) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    for key, item in items:
        found = _huge_int_path(item, f"{path}[{key}]" if isinstance(key, int) else (f"{path}.{key}" if path else str(key)))
        if found:
            return found
    return None


def load_config(path_or_name: PathLike, overrides: Sequence[str] = ()) -> Config:
    """Load a config file (or a built-in by name, e.g. ``"vod"``) and apply ``--set`` overrides.

    Args:
        path_or_name: a path to a YAML file, or a name without ``/`` and without ``.yaml``
            that names a file of :func:`builtin_config_names`. The file may start from others
            (``base:``, docs/config.md).
        overrides: ``"a.b=value"`` strings, applied in order before the config is built.
    """
    return _load(path_or_name, overrides, comments=False)[0]


def commented_config(path_or_name: PathLike, overrides: Sequence[str] = ()) -> str:
    """:func:`dump_config` of :func:`load_config`, with the comment of each section and field.

    A field's comment is the one written above it in the file its value stands in (or in a base,
    where that file gives none). Comments aside, the text is the one :func:`dump_config` gives.
    """
    cfg, src = _load(path_or_name, overrides, comments=True)
    return commented_dump(dump_config(cfg), src)


def _load(path_or_name: PathLike, overrides: Sequence[str], comments: bool) -> Tuple[Config, ConfigSource]:
    path = resolve_config_path(path_or_name)
    src = read_config_source(path, Config, comments)
    for text in overrides:
        apply_override(Config, src.raw, text)
    notes = (["its bases"] if src.bases else []) + (["--set overrides"] if overrides else [])
    source = str(path) + (f" (with {' and '.join(notes)})" if notes else "")
    return config_from_dict(src.raw, source), src


def config_differences(a: Config, b: Config) -> List[Tuple[str, Any, Any]]:
    """``(section.field, value in a, value in b)`` for each field where two configs differ, in field order.

    Values are plain data (:func:`config_to_dict`); a section that only one config has (``model``)
    gives each of its fields, with None on the side that lacks it.
    """
    plain_a, plain_b = config_to_dict(a), config_to_dict(b)
    differences = []
    for section in section_keys(Config):
        fields_a, fields_b = plain_a.get(section), plain_b.get(section)
        for key in fields_a or fields_b or {}:
            value_a = None if fields_a is None else fields_a[key]
            value_b = None if fields_b is None else fields_b[key]
            if value_a != value_b:
                differences.append((f"{section}.{key}", value_a, value_b))
    return differences


def config_to_dict(cfg: Config) -> Dict[str, Any]:
    """The config as plain data (dicts, lists, floats, ints, bools, strings), every field written.

    An absent optional section (``model`` of a data-only config) is left out.
    """
    return {k: v for k, v in to_plain(cfg).items() if v is not None}


def dump_config(cfg: Config) -> str:
    """The resolved config as YAML text; :func:`load_config` of it gives an equal config."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None)


def save_config(cfg: Config, path: PathLike) -> None:
    """Write :func:`dump_config` of ``cfg`` to ``path``."""
    Path(path).write_text(dump_config(cfg), encoding="utf-8")
