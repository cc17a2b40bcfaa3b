"""Typed, frozen configuration: one dataclass per stage, loaded strictly from YAML.

Each top-level section (``data``, ``grid``, ``augment``, ...) maps onto a frozen dataclass. A
generic engine driven by the type hints builds them: unknown keys, wrong types and missing
keys are errors naming the source and the key path, e.g.
``vod.yaml: data.point_range_m[2]: expected a number, got 'abc'``. Float fields also accept
``pi``, ``pi/N``, ``K*pi``, ``K*pi/N`` (matched by a regular expression, never evaluated) and
exponent strings such as ``1e-3`` (which PyYAML reads as a str). Derived values (grid shapes,
channel counts) are properties of :class:`Config`. A new stage is a new section. See docs/config.md.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Mapping, Sequence, Tuple, Type, TypeVar, Union
from typing import get_args, get_origin, get_type_hints

import yaml

from mvfan.errors import ConfigError, PathLike
from mvfan.structures import GridSpec

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
T = TypeVar("T")


class _FieldError(ConfigError):
    """A cross-field check failed; the engine prefixes the source and section path."""

    def __init__(self, key: str, detail: str) -> None:
        self.key = key
        self.detail = detail
        super().__init__(f"{key}: {detail}")


# --------------------------------------------------------------------------- stage sections


@dataclass(frozen=True)
class DataConfig:
    """Which dataset is read and how its points are interpreted.

    Attributes:
        dataset: ``"vod"`` (View-of-Delft) or ``"astyx"``.
        point_features: names of the point columns as stored on disk, in order; the first three
            must be ``x, y, z`` (metres, radar frame). VoD: ``x y z rcs v_r v_r_comp time``;
            Astyx: ``x y z v_r mag``.
        radar_features: the radar-assisted features R of the paper, a subset of
            ``point_features`` (VoD: ``v_r_comp v_r rcs``; Astyx: ``v_r mag``).
        classes: detection classes, in the order of the head's outputs.
        point_range_m: ``x_min y_min z_min x_max y_max z_max`` in metres (radar frame); points
            outside are dropped before any view sees them. It is also the BEV grid's range.
        root: dataset root. VoD: the folder holding ``ImageSets/`` and ``training/``, or the VoD
            top folder (then ``num_scans`` picks ``radar``, ``radar_3frames`` or ``radar_5frames``).
        num_scans: VoD only: 1, 3 or 5 accumulated radar scans. Must be 1 for Astyx.
        train_split: name of the training split (a file in the dataset's split folder).
        val_split: name of the validation split.
        camera_view_filter: VoD: keep only points that project into the camera image.
        feature_norm: column -> ``(mean, std)``; the column is replaced by ``(v - mean) / std``.
            Keys must be in ``point_features``; std > 0. Columns not named stay unnormalised.
    """

    dataset: Literal["vod", "astyx"]
    point_features: Tuple[str, ...]
    radar_features: Tuple[str, ...]
    classes: Tuple[str, ...]
    point_range_m: Tuple[float, float, float, float, float, float]
    root: str = ""
    num_scans: int = 1
    train_split: str = "train"
    val_split: str = "val"
    camera_view_filter: bool = False
    feature_norm: Dict[str, Tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.num_scans not in (1, 3, 5):
            raise _FieldError("num_scans", f"must be 1, 3 or 5, got {self.num_scans}")
        if self.dataset == "astyx" and self.num_scans != 1:
            raise _FieldError("num_scans", f"Astyx has single scans only; must be 1, got {self.num_scans}")
        _check_unique("point_features", self.point_features)
        if tuple(self.point_features[:3]) != ("x", "y", "z"):
            raise _FieldError("point_features", f"the first three must be x, y, z, got {list(self.point_features[:3])}")
        _check_unique("radar_features", self.radar_features)
        missing = [name for name in self.radar_features if name not in self.point_features]
        if missing:
            raise _FieldError("radar_features", f"{missing} not in point_features {list(self.point_features)}")
        if not self.classes:
            raise _FieldError("classes", "needs at least one class")
        _check_unique("classes", self.classes)
        _check_range("point_range_m", self.point_range_m, ("x", "y", "z"))
        for name, (_, std) in self.feature_norm.items():
            if name not in self.point_features:
                raise _FieldError(f"feature_norm.{name}", f"not in point_features {list(self.point_features)}")
            if std <= 0:
                raise _FieldError(f"feature_norm.{name}", f"std must be positive, got {std}")


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time augmentation (Sec. 4.3: flip and global scaling only).

    Attributes:
        flip_y_prob: probability of a flip about the x axis (y -> -y, yaw -> -yaw), in [0, 1].
        scale_range: ``(lo, hi)`` range of the global scaling factor of positions and boxes,
            ``0 < lo <= hi``; velocities are not scaled.
        shuffle_points: shuffle the order of each frame's points.
    """

    flip_y_prob: float = 0.5
    scale_range: Tuple[float, float] = (0.95, 1.05)
    shuffle_points: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.flip_y_prob <= 1.0:
            raise _FieldError("flip_y_prob", f"must be in [0, 1], got {self.flip_y_prob}")
        lo, hi = self.scale_range
        if not 0.0 < lo <= hi:
            raise _FieldError("scale_range", f"needs 0 < lo <= hi, got {list(self.scale_range)}")


@dataclass(frozen=True)
class GridConfig:
    """The two pillar grids (Table 1). Shapes are derived: see :attr:`Config.bev_grid`.

    Attributes:
        cylinder_range: ``rho_min phi_min z_min rho_max phi_max z_max`` (m, rad, m), where
            ``phi = atan2(y, x) + pi/2`` maps the forward half-plane to [0, pi].
        cylinder_cell: cell size ``rho`` (m), ``phi`` (rad), ``z`` (m); one rho cell spanning the
            whole range makes a cylinder pillar a column along range.
        bev_cell_m: BEV cell size ``x y z`` in metres; the BEV range is ``data.point_range_m``.
    """

    cylinder_range: Tuple[float, float, float, float, float, float]
    cylinder_cell: Tuple[float, float, float]
    bev_cell_m: Tuple[float, float, float] = (0.16, 0.16, 5.0)

    def __post_init__(self) -> None:
        _check_range("cylinder_range", self.cylinder_range, ("rho", "phi", "z"))
        if self.cylinder_range[0] < 0:
            raise _FieldError("cylinder_range", f"rho_min must be >= 0, got {self.cylinder_range[0]}")
        for key in ("cylinder_cell", "bev_cell_m"):
            if any(c <= 0 for c in getattr(self, key)):
                raise _FieldError(key, f"cell sizes must be positive, got {list(getattr(self, key))}")


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration: one section per stage, plus derived values."""

    data: DataConfig
    grid: GridConfig
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        # Build both grids now so that a range that is not a whole number of cells fails at load.
        for key, grid in (("grid.bev_cell_m", "bev_grid"), ("grid.cylinder_cell", "cylinder_grid")):
            try:
                getattr(self, grid)
            except ValueError as exc:
                raise _FieldError(key, str(exc)) from None

    @property
    def bev_grid(self) -> GridSpec:
        """BEV grid over ``data.point_range_m`` with cells ``grid.bev_cell_m`` (axes x, y, z)."""
        r = self.data.point_range_m
        return GridSpec(lower=r[:3], upper=r[3:], cell_size=self.grid.bev_cell_m, axis_names=("x", "y", "z"))

    @property
    def cylinder_grid(self) -> GridSpec:
        """Cylinder grid over ``grid.cylinder_range`` with cells ``grid.cylinder_cell`` (rho, phi, z)."""
        r = self.grid.cylinder_range
        return GridSpec(lower=r[:3], upper=r[3:], cell_size=self.grid.cylinder_cell, axis_names=("rho", "phi", "z"))

    @property
    def num_point_features(self) -> int:
        """Number of point columns C."""
        return len(self.data.point_features)

    @property
    def num_radar_features(self) -> int:
        """Number of radar-assisted features |R|."""
        return len(self.data.radar_features)


def _check_unique(key: str, names: Sequence[str]) -> None:
    duplicates = sorted({n for n in names if list(names).count(n) > 1})
    if duplicates:
        raise _FieldError(key, f"duplicate names {duplicates}")


def _check_range(key: str, values: Sequence[float], axes: Sequence[str]) -> None:
    n = len(axes)
    for axis, lo, hi in zip(axes, values[:n], values[n:]):
        if not hi > lo:
            raise _FieldError(key, f"{axis}_max must exceed {axis}_min, got [{lo}, {hi}]")


# --------------------------------------------------------------------------- generic engine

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


def _describe(value: Any) -> str:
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
        raise _error(source, path, f"expected a number, got {_describe(value)}")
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
    raise _error(source, path, f"expected {_SCALAR_NAMES[tp]}, got {_describe(value)}{hint}")


def _to_tuple(args: Tuple[Any, ...], value: Any, path: str, source: str) -> Tuple[Any, ...]:
    if not isinstance(value, (list, tuple)):
        raise _error(source, path, f"expected a list, got {_describe(value)}")
    if len(args) == 2 and args[1] is Ellipsis:
        item_types = [args[0]] * len(value)
    elif len(value) != len(args):
        raise _error(source, path, f"expected a list of {len(args)} values, got {len(value)}: {list(value)!r}")
    else:
        item_types = list(args)
    return tuple(_convert(t, v, f"{path}[{i}]", source) for i, (t, v) in enumerate(zip(item_types, value)))


def _to_dict(args: Tuple[Any, ...], value: Any, path: str, source: str) -> Dict[Any, Any]:
    if not isinstance(value, Mapping):
        raise _error(source, path, f"expected a mapping, got {_describe(value)}")
    key_type, value_type = args
    return {
        _convert(key_type, k, path, source): _convert(value_type, v, _join(path, k), source) for k, v in value.items()
    }


def _convert(tp: Any, value: Any, path: str, source: str) -> Any:
    """Check ``value`` against the type hint ``tp`` and return it in canonical form."""
    origin, args = get_origin(tp), get_args(tp)
    if dataclasses.is_dataclass(tp):
        return _to_dataclass(tp, value, path, source)
    if origin is Union:
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1:
            raise TypeError(f"config engine: only Optional[X] unions are supported, got {tp!r} at {path}")
        return None if value is None else _convert(inner[0], value, path, source)
    if origin is Literal:
        if not any(value == a and type(value) is type(a) for a in args):
            raise _error(source, path, f"expected one of {', '.join(map(repr, args))}; got {_describe(value)}")
        return value
    if origin is tuple:
        return _to_tuple(args, value, path, source)
    if origin is dict:
        return _to_dict(args, value, path, source)
    return _to_scalar(tp, value, path, source)


def _section_keys(cls: type) -> List[str]:
    return [f.name for f in dataclasses.fields(cls) if f.init]


def _unknown_key(key: Any, valid: Sequence[str], path: str, source: str) -> ConfigError:
    close = difflib.get_close_matches(str(key), valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    where = f"in {path}" if path else "at the top level"
    return _error(source, path, f"unknown key {key!r}{hint}; valid keys {where}: {', '.join(valid)}")


def _to_dataclass(cls: Type[T], value: Any, path: str, source: str) -> T:
    if not isinstance(value, Mapping):
        raise _error(source, path, f"expected a mapping (section {cls.__name__}), got {_describe(value)}")
    hints = get_type_hints(cls)
    valid = _section_keys(cls)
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
    except _FieldError as exc:
        raise _error(source, _join(path, exc.key), exc.detail) from None


def _to_plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _to_plain(v) for k, v in value.items()}
    return value


# --------------------------------------------------------------------------- overrides


def _parse_override(text: str) -> Tuple[List[str], Any]:
    key_path, sep, value_text = text.partition("=")
    keys = key_path.strip().split(".")
    if not sep or not all(k.strip() for k in keys):
        raise ConfigError(f"--set {text!r}: expected KEY.PATH=VALUE, e.g. grid.bev_cell_m=[0.08,0.08,5]")
    try:
        value = yaml.safe_load(value_text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: the value is not valid YAML: {exc}") from None
    return [k.strip() for k in keys], value


def _apply_override(raw: Dict[str, Any], text: str) -> None:
    """Set one ``a.b=value`` in the raw mapping (in place), checking the key path and the value's type.

    The value is parsed with ``yaml.safe_load``; a mapping given for a section replaces the section.
    """
    keys, value = _parse_override(text)
    tp: Any = Config
    node = raw
    for depth, key in enumerate(keys):
        path = ".".join(keys[:depth])
        inner = [a for a in get_args(tp) if a is not type(None)] if get_origin(tp) is Union else [tp]
        tp = inner[0]
        if dataclasses.is_dataclass(tp):
            if key not in _section_keys(tp):
                raise _unknown_key(key, _section_keys(tp), path, "--set")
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


# --------------------------------------------------------------------------- public API


def builtin_config_names() -> List[str]:
    """Names of the configs shipped in ``mvfan/configs`` (``vod``, ``astyx``, ...)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def builtin_config_summary(name: str) -> str:
    """The first comment line of a built-in config: what it is for."""
    for line in _resolve(name).read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def _resolve(path_or_name: PathLike) -> Path:
    text = os.fspath(path_or_name)
    if "/" in text or os.sep in text or text.endswith((".yaml", ".yml")):
        return Path(text)
    names = builtin_config_names()
    if text not in names:
        raise ConfigError(f"unknown built-in config {text!r}; built-in configs: {', '.join(names)} (or give a .yaml path)")
    return CONFIG_DIR / f"{text}.yaml"


def _check_duplicate_keys(node: Any, source: str) -> None:
    # PyYAML silently keeps the last of two equal keys; a strict loader refuses them.
    if isinstance(node, yaml.SequenceNode):
        for item in node.value:
            _check_duplicate_keys(item, source)
    elif isinstance(node, yaml.MappingNode):
        seen = set()
        for key, value in node.value:
            if isinstance(key, yaml.ScalarNode):
                if key.value in seen:
                    raise ConfigError(f"{source}, line {key.start_mark.line + 1}: duplicate key {key.value!r}")
                seen.add(key.value)
            _check_duplicate_keys(value, source)


def read_yaml(path: PathLike) -> Dict[str, Any]:
    """The raw mapping of a YAML file (``yaml.safe_load``; no python tags, no duplicate keys)."""
    source = os.fspath(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{source}: cannot read config file: {exc.strerror or exc}") from None
    try:
        _check_duplicate_keys(yaml.compose(text, Loader=yaml.SafeLoader), source)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: invalid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of sections at the top level, got {_describe(data)}")
    return data


def config_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Config:
    """Build and validate a :class:`Config` from a plain mapping; errors name ``source``."""
    return _to_dataclass(Config, data, "", source)


def load_config(path_or_name: PathLike, overrides: Sequence[str] = ()) -> Config:
    """Load a config file (or a built-in by name, e.g. ``"vod"``) and apply ``--set`` overrides.

    Args:
        path_or_name: a path to a YAML file, or a name without ``/`` and without ``.yaml``
            that names a file of :func:`builtin_config_names`.
        overrides: ``"a.b=value"`` strings, applied in order before the config is built.
    """
    path = _resolve(path_or_name)
    raw = read_yaml(path)
    for text in overrides:
        _apply_override(raw, text)
    source = str(path) + (" (with --set overrides)" if overrides else "")
    return config_from_dict(raw, source)


def config_to_dict(cfg: Config) -> Dict[str, Any]:
    """The config as plain data (dicts, lists, floats, ints, bools, strings), every field written."""
    return _to_plain(cfg)


def dump_config(cfg: Config) -> str:
    """The resolved config as YAML text; :func:`load_config` of it gives an equal config."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None)


def save_config(cfg: Config, path: PathLike) -> None:
    """Write :func:`dump_config` of ``cfg`` to ``path``."""
    Path(path).write_text(dump_config(cfg), encoding="utf-8")
