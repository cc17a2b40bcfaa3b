"""The generic conversion behind :mod:`mvfan.config`: frozen dataclasses built strictly from YAML.

Driven by the type hints of the dataclasses: str, int, float, bool, ``Literal``, ``Optional``,
fixed and variable ``Tuple``, ``Dict`` and nested dataclasses. Unknown keys, wrong types and
missing keys are :class:`~mvfan.errors.ConfigError` naming the source and the key path. Float
fields also accept ``pi``, ``pi/N``, ``K*pi``, ``K*pi/N`` (matched by a regular expression,
never evaluated) and exponent strings such as ``1e-3`` (which PyYAML reads as a str).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
from pathlib import Path
from typing import Any, Dict, List, Literal, Mapping, Optional, Sequence, Tuple, Type, TypeVar, Union
from typing import get_args, get_origin, get_type_hints

import yaml

from mvfan.errors import ConfigError, PathLike

T = TypeVar("T")


class FieldError(ConfigError):
    """A cross-field check failed; the engine prefixes the source and section path."""

    def __init__(self, key: str, detail: str) -> None:
        self.key = key
        self.detail = detail
        super().__init__(f"{key}: {detail}")



_NUM = r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_ANGLE_RE = re.compile(rf"^\s*(?P<sign>[+-]?)\s*(?:(?P<k>{_NUM})\s*\*\s*)?pi\s*(?:/\s*(?P<n>{_NUM}))?\s*$")
_EXPONENT_RE = re.compile(r"^\s*[+-]?(?:\d+(?:\.\d*)?|\.\d+)[eE][+-]?\d+\s*$")


def parse_angle(text: str) -> float:
    """``pi``, ``pi/N``, ``K*pi`` or ``K*pi/N`` (optional sign) -> radians; ValueError otherwise."""
    match = _ANGLE_RE.match(text)
    if match is None:
        raise ValueError(f"not an angle of the form pi, pi/N, K*pi or K*pi/N: {text!r}")
    k = float(match["k"]) if match["k"] else 1.0
    n = float(match["n"]) if match["n"] else 1.0
    if n == 0:
        raise ValueError(f"division by zero in {text!r}")
    value = k * math.pi / n
    return -value if match["sign"] == "-" else value


def _join(path: str, key: Any) -> str:
    return f"{path}.{key}" if path else str(key)


def _error(source: str, path: str, message: str) -> ConfigError:
    return ConfigError(f"{source}: {path}: {message}" if path else f"{source}: {message}")


def describe(value: Any) -> str:
    if isinstance(value, (dict, list, tuple)):
        return f"a {type(value).__name__} {value!r}"[:120]
    return repr(value)


def _to_float(value: Any, path: str, source: str) -> float:
    if isinstance(value, str) and _EXPONENT_RE.match(value):
        result = float(value)
    elif isinstance(value, str):
        try:
            result = parse_angle(value)
        except ValueError:
            raise _error(source, path, f"expected a number or an angle such as pi/1280, got {value!r}") from None
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        result = float(value)
    else:
        raise _error(source, path, f"expected a number, got {describe(value)}")
    if not math.isfinite(result):
        raise _error(source, path, f"expected a finite number, got {value!r}")
    return result


_SCALAR_NAMES = {bool: "true or false", int: "an integer", str: "a string"}


def _to_scalar(tp: type, value: Any, path: str, source: str) -> Any:
    if tp is float:
        return _to_float(value, path, source)
    if tp not in _SCALAR_NAMES:
        raise TypeError(f"config engine: unsupported field type {tp!r} at {path}")
    if isinstance(value, tp) and not (tp is int and isinstance(value, bool)):
        return value
    hint = " (YAML reads yes/no/on/off/true/false as booleans: quote it)" if tp is str and isinstance(value, bool) else ""
    raise _error(source, path, f"expected {_SCALAR_NAMES[tp]}, got {describe(value)}{hint}")


def _to_tuple(args: Tuple[Any, ...], value: Any, path: str, source: str) -> Tuple[Any, ...]:
    if not isinstance(value, (list, tuple)):
        raise _error(source, path, f"expected a list, got {describe(value)}")
    if len(args) == 2 and args[1] is Ellipsis:
        item_types = [args[0]] * len(value)
    elif len(value) != len(args):
        raise _error(source, path, f"expected a list of {len(args)} values, got {len(value)}: {list(value)!r}")
    else:
        item_types = list(args)
    return tuple(_convert(t, v, f"{path}[{i}]", source) for i, (t, v) in enumerate(zip(item_types, value)))


def _to_dict(args: Tuple[Any, ...], value: Any, path: str, source: str) -> Dict[Any, Any]:
    if not isinstance(value, Mapping):
        raise _error(source, path, f"expected a mapping, got {describe(value)}")
    key_type, value_type = args
    return {
        _convert(key_type, k, path, source): _convert(value_type, v, _join(path, k), source) for k, v in value.items()
    }


def _convert(tp: Any, value: Any, path: str, source: str) -> Any:
    """Check ``value`` against the type hint ``tp`` and return it in canonical form."""
    origin, args = get_origin(tp), get_args(tp)
    if dataclasses.is_dataclass(tp):
        return to_dataclass(tp, value, path, source)
    if origin is Union:
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1:
            raise TypeError(f"config engine: only Optional[X] unions are supported, got {tp!r} at {path}")
        return None if value is None else _convert(inner[0], value, path, source)
    if origin is Literal:
        if not any(value == a and type(value) is type(a) for a in args):
            raise _error(source, path, f"expected one of {', '.join(map(repr, args))}; got {describe(value)}")
        return value
    if origin is tuple:
        return _to_tuple(args, value, path, source)
    if origin is dict:
        return _to_dict(args, value, path, source)
    return _to_scalar(tp, value, path, source)


def section_keys(cls: type) -> List[str]:
    return [f.name for f in dataclasses.fields(cls) if f.init]


def _unknown_key(key: Any, valid: Sequence[str], path: str, source: str) -> ConfigError:
    close = difflib.get_close_matches(str(key), valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    where = f"in {path}" if path else "at the top level"
    return _error(source, path, f"unknown key {key!r}{hint}; valid keys {where}: {', '.join(valid)}")


def to_dataclass(cls: Type[T], value: Any, path: str, source: str) -> T:
    if not isinstance(value, Mapping):
        raise _error(source, path, f"expected a mapping (section {cls.__name__}), got {describe(value)}")
    hints = get_type_hints(cls)
    valid = section_keys(cls)
    for key in value:
        if key not in valid:
            raise _unknown_key(key, valid, path, source)
    required = [
        f.name for f in dataclasses.fields(cls)
        if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    missing = [name for name in required if name not in value]
    if missing:
        raise _error(source, path, f"missing required key(s): {', '.join(missing)}")
    kwargs = {key: _convert(hints[key], item, _join(path, key), source) for key, item in value.items()}
    try:
        return cls(**kwargs)
    except FieldError as exc:
        raise _error(source, _join(path, exc.key), exc.detail) from None


def check_partial(cls: type, value: Any, path: str, source: str) -> None:
    """Check the fields a mapping gives for the section ``cls`` (keys and types), not that it is complete.

    A file with a ``base:`` gives some fields of a section; checks across fields and missing keys wait
    for the whole merged config.
    """
    if not isinstance(value, Mapping):
        raise _error(source, path, f"expected a mapping of {cls.__name__} fields, got {describe(value)}")
    hints, valid = get_type_hints(cls), section_keys(cls)
    for key, item in value.items():
        if key not in valid:
            raise _unknown_key(key, valid, path, source)
        _convert(hints[key], item, _join(path, key), source)


def unknown_key(key: Any, valid: Sequence[str], path: str, source: str) -> ConfigError:
    """The error for a key that is not in ``valid``, with the closest valid key as a hint."""
    return _unknown_key(key, valid, path, source)


def to_plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: to_plain(v) for k, v in value.items()}
    return value


# --------------------------------------------------------------------------- overrides


def _parse_override(text: str) -> Tuple[List[str], Any]:
    key_path, sep, value_text = text.partition("=")
    keys = key_path.strip().split(".")
    if not sep or not all(k.strip() for k in keys):
        raise ConfigError(f"--set {text!r}: expected KEY.PATH=VALUE, e.g. grid.bev_cell_m=[0.08,0.08,5]")
    value = safe_load_yaml(value_text, f"--set {text!r}", "the value is not valid YAML")
    return [k.strip() for k in keys], value


def apply_override(root: type, raw: Dict[str, Any], text: str) -> None:
    """Set one ``a.b=value`` in the raw mapping (in place), checking the key path and the value's type.

    The value is parsed with ``yaml.safe_load``; a mapping given for a section replaces the section.
    """
    keys, value = _parse_override(text)
    tp: Any = root
    node = raw
    for depth, key in enumerate(keys):
        path = ".".join(keys[:depth])
        inner = [a for a in get_args(tp) if a is not type(None)] if get_origin(tp) is Union else [tp]
        tp = inner[0]
        if dataclasses.is_dataclass(tp):
            if key not in section_keys(tp):
                raise _unknown_key(key, section_keys(tp), path, "--set")
            child_tp = get_type_hints(tp)[key]
        elif get_origin(tp) is dict:
            child_tp = get_args(tp)[1]
        else:
            raise _error("--set", path, f"is a value, not a section; cannot set {'.'.join(keys)!r}")
        if depth == len(keys) - 1:
            _convert(child_tp, value, ".".join(keys), "--set")
            node[key] = value
        else:
            if not isinstance(node.get(key), dict):
                node[key] = {}
            node = node[key]
        tp = child_tp



def _check_duplicate_keys(root: Any, source: str) -> None:
    """Refuse equal keys in one mapping (PyYAML silently keeps the last; a strict loader refuses them).

    Every node is visited once: aliases share nodes, so a recursive walk would take exponential
    time on a "billion laughs" file of nested aliases.
    """
    stack, seen_nodes = [root], set()
    while stack:
        node = stack.pop()
        if id(node) in seen_nodes:
            continue
        seen_nodes.add(id(node))
        if isinstance(node, yaml.SequenceNode):
            stack.extend(node.value)
        elif isinstance(node, yaml.MappingNode):
            keys = set()
            for key, value in node.value:
                if isinstance(key, yaml.ScalarNode):
                    if key.value in keys:
                        raise ConfigError(f"{source}, line {key.start_mark.line + 1}: duplicate key {key.value!r}")
                    keys.add(key.value)
                stack.append(value)


# What PyYAML's safe constructors leak for values they cannot build: an integer beyond Python's
# 4300-digit limit, `!!timestamp astyx`, `!!bool maybe`, `!!int ""`, ...
_CONSTRUCTOR_ERRORS = (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError)


def safe_load_yaml(text: str, source: str, invalid: str = "invalid YAML", check_duplicates: bool = False) -> Any:
    """``yaml.safe_load`` of untrusted text; every failure is a ConfigError "SOURCE[, line N]: INVALID: ...".

    With ``check_duplicates`` equal keys in one mapping are refused too.
    """
    try:
        if check_duplicates:
            _check_duplicate_keys(yaml.compose(text, Loader=yaml.SafeLoader), source)
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: {invalid}: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{source}: {invalid}: lists or mappings nested too deeply") from None
    except _CONSTRUCTOR_ERRORS as exc:
        line = _unreadable_scalar_line(text)
        where = f"{source}, line {line}" if line is not None else source
        raise ConfigError(f"{where}: {invalid}: a value cannot be read ({type(exc).__name__}: {exc})"[:300]) from None


def _unreadable_scalar_line(text: str) -> Optional[int]:
    """1-based line of the first scalar that PyYAML's safe constructors fail on (None if none is found)."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except (ValueError, yaml.YAMLError, RecursionError):
        return None
    loader, stack, seen = yaml.SafeLoader(""), [root], set()
    while stack:
        node = stack.pop()
        if node is None or id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, yaml.ScalarNode):
            try:
                loader.construct_object(node)
            except Exception:  # noqa: BLE001 - locating the failure that safe_load_yaml already reported
                return node.start_mark.line + 1
        elif isinstance(node, yaml.MappingNode):
            stack.extend(v for pair in reversed(node.value) for v in reversed(pair))
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(reversed(node.value))
    return None


def read_yaml(path: PathLike) -> Dict[str, Any]:
    """The raw mapping of a YAML file (``yaml.safe_load``; no python tags, no duplicate keys).

    Whatever an untrusted file holds, every failure is a ConfigError naming the file.
    """
    return read_yaml_text(path)[1]


def read_yaml_text(path: PathLike) -> Tuple[str, Dict[str, Any]]:
    """The text of a YAML file and its raw mapping, as :func:`read_yaml` reads it."""
    source = os.fspath(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{source}: not UTF-8 text (byte {exc.start}); a config is a UTF-8 YAML file") from None
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read config file: {exc.strerror or exc}") from None
    data = safe_load_yaml(text, source, check_duplicates=True)
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of sections at the top level, got {describe(data)}")
    return text, data
