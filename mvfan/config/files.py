"""Config files that start from other files (``base:``), and the comments of a resolved config.

A config file may name, in a top-level ``base:``, the files it starts from: a built-in config name
(``vod_mvfan``) or a ``.yaml`` path relative to the file's folder, or a list of them. The bases are
merged field by field and must not set the same field (so their order never matters); the file's
own fields then replace theirs, each value whole (a list, a mapping). A base may have a base of its
own, as every built-in model config has (its dataset file and the shared parts in ``parts/``), but
that one may not: every value of a config is found within two levels of bases. See docs/config.md,
"Deriving a config".
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Tuple, Union, get_args, get_origin, get_type_hints

import yaml

from mvfan.config.convert import check_partial, describe, read_yaml_text, section_keys, unknown_key
from mvfan.errors import ConfigError, PathLike

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"

Comments = Dict[Tuple[str, ...], Tuple[str, ...]]


@dataclass(frozen=True)
class ConfigSource:
    """A config file read together with its bases.

    Attributes:
        path: the file.
        raw: the merged mapping of sections; fields no file writes are left to the defaults.
        origin: ``(section, field)`` -> the file the field's value stands in.
        comments: ``(section,)`` or ``(section, field)`` -> the comment lines written above it in
            the file its value stands in (or in a base, where that file gives none); filled only
            when read with ``comments=True``.
        header: the comment lines that open the file (filled with ``comments=True``).
        bases: the file's ``base:`` entries as written.
    """

    path: Path
    raw: Dict[str, Any]
    origin: Dict[Tuple[str, str], Path]
    comments: Comments
    header: Tuple[str, ...]
    bases: Tuple[str, ...]


def builtin_config_names() -> List[str]:
    """Names of the configs shipped in ``mvfan/configs`` (``vod``, ``astyx``, ...); ``parts/`` is not one."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def is_config_name(text: str) -> bool:
    """A built-in name has no ``/`` and no ``.yaml``/``.yml`` suffix; anything else is a path."""
    return not ("/" in text or os.sep in text or text.endswith((".yaml", ".yml")))


def resolve_config_path(path_or_name: PathLike) -> Path:
    """The file of a built-in config name, or the path as given."""
    text = os.fspath(path_or_name)
    if not is_config_name(text):
        return Path(text)
    names = builtin_config_names()
    if text not in names:
        raise ConfigError(f"unknown built-in config {text!r}; built-in configs: {', '.join(names)} (or give a .yaml path)")
    return CONFIG_DIR / f"{text}.yaml"


def read_config_source(path: PathLike, root: type, comments: bool = False) -> ConfigSource:
    """Read a config file and its bases into one mapping of sections of the dataclass ``root``.

    Keys and value types are checked in the file that writes them, so an error names that file;
    checks across fields and missing keys wait for the whole config. A file without ``base:``
    gives its mapping unchanged. ``comments`` also collects the files' comments.
    """
    return _read(Path(path), root, comments, ())


def _read(path: Path, root: type, comments: bool, chain: Tuple[Path, ...]) -> ConfigSource:
    source = os.fspath(path)
    text, raw = read_yaml_text(path)
    sections = section_keys(root)
    for key in raw:
        if key not in sections and key != "base":
            raise unknown_key(key, sections + ["base"], "", source)
    bases = _base_entries(raw.pop("base"), source) if "base" in raw else ()
    header, notes = _comments(text) if comments else ((), {})
    if chain or bases:  # a part of a derived config: each file's keys and types are checked where they stand
        for section, fields in raw.items():
            check_partial(_section_type(root, section), fields, section, source)
    origin = {(s, k): path for s, fields in raw.items() if isinstance(fields, Mapping) for k in fields}
    if not bases:
        return ConfigSource(path, raw, origin, notes, header, ())
    if len(chain) == 2:
        names = " -> ".join(p.name for p in chain + (path,))
        raise ConfigError(f"{chain[0]}: base: too deep: {names} -> {', '.join(bases)}; a base may have a base, "
                          f"but that one may not (at most two levels; derive from a built-in config or a file like one)")
    merged: Dict[str, Dict[str, Any]] = {}
    merged_origin: Dict[Tuple[str, str], Path] = {}
    merged_notes: Comments = {}
    read: Dict[Path, str] = {}
    for entry in bases:
        base_path = _find_base(entry, path, source)
        key = base_path.resolve()
        if key in {p.resolve() for p in chain + (path,)}:
            cycle = " -> ".join(p.name for p in chain + (path, base_path))
            raise ConfigError(f"{source}: base: {_short(entry)} leads back to a file that derives from it: {cycle}")
        if key in read:
            raise ConfigError(f"{source}: base: {_short(entry)} names the same file as {_short(read[key])}")
        read[key] = entry
        base = _read(base_path, root, comments, chain + (path,))
        for (section, field), where in base.origin.items():
            if (section, field) in merged_origin:
                raise ConfigError(f"{source}: base: {section}.{field} is set by both {merged_origin[section, field]} and {where}; "
                                  "bases must not set the same field: keep one as a base and write what you need of the other in this file")
            merged.setdefault(section, {})[field] = base.raw[section][field]
            merged_origin[section, field] = where
        merged_notes.update(base.comments)
    for section, fields in raw.items():
        merged.setdefault(section, {}).update(fields)
        merged_origin.update({(section, k): path for k in fields})
    merged_notes.update(notes)  # the file's own comments replace the bases' (a field it sets without one keeps theirs)
    return ConfigSource(path, merged, merged_origin, merged_notes, header, bases)


def _base_entries(value: Any, source: str) -> Tuple[str, ...]:
    entries = [value] if isinstance(value, str) else value
    if not isinstance(entries, list) or not entries or not all(isinstance(e, str) and e.strip() for e in entries):
        raise ConfigError(f"{source}: base: expected a config name or a .yaml path, or a list of them, got {describe(value)}")
    return tuple(entries)


def _find_base(entry: str, path: Path, source: str) -> Path:
    if is_config_name(entry):
        names = builtin_config_names()
        if entry not in names:
            raise ConfigError(f"{source}: base: unknown built-in config {_short(entry)}; built-in configs: {', '.join(names)} "
                              f"(or a .yaml path, relative to {path.parent})")
        return CONFIG_DIR / f"{entry}.yaml"
    found = Path(entry) if Path(entry).is_absolute() else path.parent / entry
    try:
        is_file = found.is_file()
    except (OSError, ValueError) as exc:  # a name too long, a NUL byte
        raise ConfigError(f"{source}: base: {_short(entry)}: not a usable file name ({type(exc).__name__})") from None
    if not is_file:
        raise ConfigError(f"{source}: base: {_short(entry)}: no such file {_short(str(found))}")
    return found


def _short(text: str) -> str:
    return repr(text) if len(text) <= 100 else repr(text[:80]) + f"... ({len(text)} characters)"


def _section_type(root: type, section: str) -> type:
    tp = get_type_hints(root)[section]
    inner = [a for a in get_args(tp) if a is not type(None)] if get_origin(tp) is Union else [tp]
    assert dataclasses.is_dataclass(inner[0]), f"config sections are dataclasses, not {tp!r}"
    return inner[0]


# --------------------------------------------------------------------------- comments


def _comments(text: str) -> Tuple[Tuple[str, ...], Comments]:
    """The opening comment lines of a file, and the comment lines above each section and field.

    The text has been read by :func:`read_yaml_text` already, so it composes.
    """
    lines = text.splitlines()
    header = []
    for line in lines:
        if not line.startswith("#"):
            break
        header.append(line)
    if len(header) < len(lines) and lines[len(header)].strip() and not lines[len(header)].startswith("base:"):
        header = []  # neither a blank line nor base: after it: the comment of the first section

    def above(node: yaml.Node) -> Tuple[str, ...]:
        end = start = node.start_mark.line
        while start > 0 and lines[start - 1].lstrip().startswith("#"):
            start -= 1
        return tuple(line.strip() for line in lines[start:end])

    notes: Comments = {}
    root = yaml.compose(text, Loader=yaml.SafeLoader)
    for key, value in root.value if isinstance(root, yaml.MappingNode) else ():
        if not isinstance(key, yaml.ScalarNode):
            continue
        notes[(key.value,)] = above(key)
        for field, _ in value.value if isinstance(value, yaml.MappingNode) else ():
            if isinstance(field, yaml.ScalarNode) and field.start_mark.line > key.start_mark.line:
                notes[(key.value, field.value)] = above(field)
    return tuple(header), {k: v for k, v in notes.items() if v}


def commented_dump(text: str, src: ConfigSource) -> str:
    """Add the files' comments to ``text``, the :func:`~mvfan.config.load.dump_config` of ``src``'s config.

    Every line of ``text`` stays as it is; each section and field gets the comment lines of the
    file its value stands in, and the opening comment of ``src.path`` comes first.
    """
    out = list(src.header)
    if src.bases:
        out.append(f"# Resolved from {src.path.name} (base: {', '.join(src.bases)}): every field written out, "
                   "with the comment of the file it stands in.")
    written = {section for section, _ in src.origin}
    section = ""
    for line in text.splitlines():
        if line and not line[0].isspace():  # a section: "model:"
            section = line.split(":", 1)[0]
            out.append("")
            if section not in written:
                out.append("# Not written in the file or its bases: the defaults (docs/config.md).")
            out.extend(src.comments.get((section,), ()))
        elif line.startswith("  ") and line[2:3] not in (" ", "-", ""):  # a field: "  knn_k: 16"
            out.extend("  " + c for c in src.comments.get((section, line[2:].split(":", 1)[0]), ()))
        out.append(line)
    return "\n".join(out).lstrip("\n") + "\n"
