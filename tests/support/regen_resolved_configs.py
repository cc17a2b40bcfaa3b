"""Write tests/data/resolved_configs/NAME.yaml: the resolved form of each config the project ships.

NAME is a built-in config (mvfan/configs/NAME.yaml) or benchmarks/astyx_configs/NAME.yaml (the configs
docs/results.md was trained with). tests/test_builtin_configs.py compares each, field by field, with
these files, so that a change to a YAML file that changes what a shipped config resolves to fails a
test. When a change is meant (a new field, a new default), regenerate only what it is meant to change:

    python tests/support/regen_resolved_configs.py --fields train.precision,train.new_field
        update only these key paths in every fixture (added, changed or removed) and refuse any
        other difference, which the change did not mean
    python tests/support/regen_resolved_configs.py vod_mvfan
        write the named fixtures from scratch (a new config)
    python tests/support/regen_resolved_configs.py
        write every fixture from scratch

and read the git diff of tests/data/resolved_configs/ before committing it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Dict, Iterator, List, Sequence, Tuple

import yaml

from mvfan.config import builtin_config_names, config_to_dict, dump_config, load_config

FIXTURES = Path(__file__).resolve().parents[1] / "data" / "resolved_configs"
BENCHMARK_CONFIGS = Path(__file__).resolve().parents[2] / "benchmarks" / "astyx_configs"


def shipped_configs() -> Dict[str, str]:
    """Fixture name -> what :func:`load_config` is given: the built-in names, the benchmark configs' paths."""
    configs = {name: name for name in builtin_config_names()}
    configs.update({p.stem: str(p) for p in sorted(BENCHMARK_CONFIGS.glob("*.yaml"))})
    return configs


def leaves(value: Any, path: str = "") -> Iterator[Tuple[str, Any]]:
    """``(key.path[i], value)`` for every scalar of nested dicts and lists (empty ones as leaves)."""
    if isinstance(value, dict) and value:
        for key, item in value.items():
            yield from leaves(item, f"{path}.{key}" if path else str(key))
    elif isinstance(value, list) and value:
        for i, item in enumerate(value):
            yield from leaves(item, f"{path}[{i}]")
    else:
        yield path, value


def field_differences(expected: Dict[str, Any], actual: Dict[str, Any]) -> List[str]:
    """One line per key path where two plain configs differ, e.g. ``model.knn_k: 16 != 8``."""
    a, b = dict(leaves(expected)), dict(leaves(actual))
    lines = []
    for path in list(a) + [p for p in b if p not in a]:
        if path not in b:
            lines.append(f"{path}: {a[path]!r} is gone")
        elif path not in a:
            lines.append(f"{path}: new, {b[path]!r}")
        elif a[path] != b[path] or type(a[path]) is not type(b[path]):
            lines.append(f"{path}: {a[path]!r} != {b[path]!r}")
    return lines


def _selected(path: str, fields: Sequence[str]) -> bool:
    return any(path == f or path.startswith(f + ".") or path.startswith(f + "[") for f in fields)


def update_fields(name: str, fields: Sequence[str]) -> str:
    """The fixture of ``name`` with only ``fields`` taken from today's resolution; other changes refused."""
    old = yaml.safe_load((FIXTURES / f"{name}.yaml").read_text(encoding="utf-8"))
    new = config_to_dict(load_config(shipped_configs()[name]))
    unmeant = [line for line in field_differences(old, new) if not _selected(line.partition(":")[0], fields)]
    if unmeant:
        raise SystemExit(f"{name}: differences outside --fields {','.join(fields)}:\n  " + "\n  ".join(unmeant))
    return dump_config(load_config(shipped_configs()[name]))


def main(argv: Sequence[str] = ()) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("names", nargs="*", help="configs to write from scratch (default: all)")
    parser.add_argument("--fields", default="", help="comma-separated key paths: update only these in every fixture")
    args = parser.parse_args(argv)
    fields = [f.strip() for f in args.fields.split(",") if f.strip()]
    configs = shipped_configs()
    names = args.names or list(configs)
    unknown = [name for name in names if name not in configs]
    if unknown:
        raise SystemExit(f"not a shipped config: {', '.join(unknown)}; shipped: {', '.join(configs)}")
    FIXTURES.mkdir(parents=True, exist_ok=True)
    texts = {name: update_fields(name, fields) if fields else dump_config(load_config(configs[name])) for name in names}
    for name, text in texts.items():  # written only once every name passed
        (FIXTURES / f"{name}.yaml").write_text(text, encoding="utf-8")
        print(f"wrote {FIXTURES / name}.yaml")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
