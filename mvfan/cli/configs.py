"""The config commands: configs (the built-in list) and config (a resolved config, or where two differ)."""

from __future__ import annotations

import argparse

__all__ = ["add_configs"]


def add_configs(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("configs", help="list the built-in configs", description="List the built-in configs with a line each.")
    p.set_defaults(run=run_configs)
    p = sub.add_parser(
        "config",
        help="print a resolved config, or the fields where two differ",
        description="Load a config (a built-in name such as `vod`, or a YAML file, with its `base:` files), apply --set "
        "overrides and print the resolved config as YAML, every field with the comment of the file it stands in; "
        "the output loads back unchanged. With --diff OTHER, print only the fields where OTHER differs from it.",
    )
    p.add_argument("config", help="built-in config name or path to a YAML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field of CONFIG, e.g. --set grid.bev_cell_m=[0.08,0.08,5] (repeatable)")
    p.add_argument("--diff", metavar="OTHER", help="built-in config name or YAML file: print the fields where OTHER differs "
                   "from CONFIG (after CONFIG's --set overrides), one `section.field: CONFIG's value -> OTHER's value` a line")
    p.set_defaults(run=run_config)


def run_configs(args: argparse.Namespace) -> int:
    from mvfan.config import builtin_config_names, builtin_config_summary

    for name in builtin_config_names():
        print(f"{name:<24} {builtin_config_summary(name)}")
    return 0


def run_config(args: argparse.Namespace) -> int:
    from mvfan.config import commented_config, config_differences, load_config

    if args.diff is None:
        print(commented_config(args.config, args.overrides), end="")
        return 0
    differences = config_differences(load_config(args.config, args.overrides), load_config(args.diff))
    count = f"{len(differences)} field{'s' if len(differences) != 1 else ''} differ{'s' if len(differences) == 1 else ''}"
    print(f"# {args.config} -> {args.diff}: {count}" if differences else f"# {args.config} -> {args.diff}: no field differs")
    for key, a, b in differences:
        print(f"{key}: {_flow(a)} -> {_flow(b)}")
    return 0


def _flow(value: object) -> str:
    """A field value on one line, as YAML flow text; None (the section is absent) as ``(absent)``."""
    import yaml

    return "(absent)" if value is None else yaml.safe_dump([value], default_flow_style=True, width=1 << 30).strip()[1:-1]
