"""The `mvfan` command line (also `python -m mvfan`).

Every error caused by user input is an MvfanError: it is printed as one line without a
traceback and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
from typing import Optional, Sequence

from mvfan import __version__
from mvfan.errors import MvfanError

DESCRIPTION = """\
mvfan: 3D object detection on 4D radar point clouds (MVFAN, PointPillars) on
View-of-Delft and Astyx HiRes2019.

subcommands:
  simulate   write a simulated radar dataset in the exact VoD or Astyx on-disk format
  inspect    summarise a dataset split, or show one frame's points and boxes
  configs    list the built-in configs
  config     print a resolved config (built-in name or YAML file, with --set overrides)
  train      train a model config (the paper's recipe; resumable; multi-GPU with torchrun)
  evaluate   score a checkpoint or a folder of detection files with the official VoD or Astyx protocol
  predict    write a split's detection files with a checkpoint (for the official devkits)
  visualize  draw bird's-eye-view PNGs of ground truth and a checkpoint's detections
  export     write a checkpoint's weights and resolved config alone (a file to share)
  demo       simulate a small VoD dataset, train MVFAN, evaluate and draw it, in minutes on a CPU
  bench      inference latency per frame of PointPillars and MVFAN (median, p90, stages, memory)
  perturb    write a detection folder from a split's ground truth with noise, misses and false positives

Run `mvfan SUBCOMMAND --help` for the options of each.
"""


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a simulated VoD- or Astyx-format dataset",
        description="Simulate radar scenes (ego vehicle, road users, static world, clutter) and write them "
        "in the exact on-disk format of View-of-Delft or Astyx HiRes2019, so the real loaders read them. "
        "Prints the mean points per frame and the share of moving points at the end.",
    )
    p.add_argument("--format", choices=("vod", "astyx"), required=True, help="on-disk format to write")
    p.add_argument("--out", required=True, help="output folder (created; must be empty unless --overwrite)")
    p.add_argument("--frames", type=int, default=100, help="number of frames (default 100)")
    p.add_argument("--scans", type=int, choices=(1, 3, 5), default=1, help="accumulated radar scans per frame (VoD only; default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed; each frame has its own stream (default 0)")
    p.add_argument("--val-fraction", type=float, default=0.2, help="share of frames listed in ImageSets/val.txt (default 0.2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    from mvfan.reliability import Interrupted
    from mvfan.sim import write_dataset

    try:
        summary = write_dataset(
            args.format, args.out, args.frames, scans=args.scans, seed=args.seed, progress=not args.no_progress,
            val_fraction=args.val_fraction, overwrite=args.overwrite,
        )
    except Interrupted as err:
        raise err.note(f"the frames written so far in {args.out} have no split lists, so no command reads the folder as a "
                       "dataset: `mvfan simulate ... --overwrite` writes it again")
    print(summary.format())
    return 0


def _add_inspect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise a dataset split or show one frame",
        description="Summarise a split (frames, points per frame, objects per class, frames without points "
        "or labels) or, with --frame, list one frame's points and boxes in the radar frame "
        "(x forward, y left, z up; boxes as x y z l w h yaw). Check a conversion before you train for days.",
    )
    p.add_argument("--dataset", choices=("vod", "astyx"), required=True)
    p.add_argument("--root", required=True, help="VoD: the folder holding ImageSets/ and training/ (e.g. .../radar_5frames); "
                   "Astyx: the release folder dataset_astyx_hires2019")
    p.add_argument("--split", default="train", help="split list name (default train)")
    p.add_argument("--scans", type=int, choices=(1, 3, 5), default=1, help="VoD variant when --root is the VoD top folder")
    p.add_argument("--frame", help="show this frame instead of the split summary")
    p.add_argument("--config", help="config whose data.point_range_m defines the detection range (default: the dataset's built-in config)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(run=_run_inspect)


def _run_inspect(args: argparse.Namespace) -> int:
    from mvfan.config import load_config
    from mvfan.data.inspect import describe_frame, format_frame, format_summary, open_dataset, summarize_split

    cfg = load_config(args.config or args.dataset)
    if cfg.data.dataset != args.dataset:
        raise MvfanError(f"--config: {args.config} is a {cfg.data.dataset} config, but --dataset is {args.dataset}")
    ds = open_dataset(args.dataset, args.root, args.split, args.scans)
    point_range = cfg.data.point_range_m
    if args.frame is not None:
        result = describe_frame(ds, args.frame, point_range)
        print(json.dumps(result) if args.json else format_frame(result))
    else:
        result = summarize_split(ds, point_range, progress=not args.json and sys.stderr.isatty())
        print(json.dumps(result, indent=2) if args.json else format_summary(result))
    return 0


def _add_configs(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("configs", help="list the built-in configs", description="List the built-in configs with a line each.")
    p.set_defaults(run=_run_configs)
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
    p.set_defaults(run=_run_config)


def _run_configs(args: argparse.Namespace) -> int:
    from mvfan.config import builtin_config_names, builtin_config_summary

    for name in builtin_config_names():
        print(f"{name:<24} {builtin_config_summary(name)}")
    return 0


def _run_config(args: argparse.Namespace) -> int:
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


def _add_perturb(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "perturb",
        help="write perturbed detections from a split's ground truth (to test an evaluation pipeline)",
        description="Write a detection folder from a split's ground truth: each object is kept with probability "
        "1 - miss rate and jittered (centre, size, yaw), with a score that falls with the jitter, plus random false "
        "positives. Works on simulated and real data; deterministic for a seed.",
    )
    p.add_argument("--dataset", choices=("vod", "astyx"), required=True)
    p.add_argument("--data-root", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--out", required=True, help="output folder (created; must be empty unless --overwrite)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--miss-rate", type=float, default=0.1)
    p.add_argument("--false-positives", type=float, default=1.0, help="mean false positives per frame (default 1)")
    p.add_argument("--center-sigma", type=float, default=0.2, help="centre jitter, metres (default 0.2)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=_run_perturb)


def _run_perturb(args: argparse.Namespace) -> int:
    from mvfan.reliability import Interrupted
    from mvfan.sim.detections import write_perturbed_detections

    try:
        summary = write_perturbed_detections(
            args.dataset, args.data_root, args.split, args.out, seed=args.seed, miss_rate=args.miss_rate,
            false_positives_per_frame=args.false_positives, center_sigma_m=args.center_sigma,
            progress=not args.no_progress, overwrite=args.overwrite,
        )
    except Interrupted as err:
        raise err.note(f"`mvfan perturb ... --out {args.out} --overwrite` writes it again")
    print(summary.format())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mvfan", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"mvfan {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    _add_simulate(sub)
    _add_inspect(sub)
    _add_configs(sub)
    from mvfan.cli_run import add_evaluate, register

    register(sub)
    add_evaluate(sub)
    _add_perturb(sub)
    from mvfan import cli_bench

    cli_bench.register(sub)
    return parser


# A full disk, a read-only one, missing permissions, a disk quota: the command ends with one line.
_DISK_ERRORS = (errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, getattr(errno, "EDQUOT", errno.ENOSPC))

# Commands that train: their CPU results are made bitwise reproducible (see _reproducible_process).
_TRAINING_COMMANDS = ("train", "demo")
# Commands that run models: freed activations are kept for reuse (mvfan/engine/memory.py).
_MODEL_COMMANDS = ("train", "demo", "predict", "evaluate", "visualize", "bench")


def _reproducible_process(argv: Sequence[str]) -> None:
    """Restart this process once with ``MKL_CBWR=AUTO,STRICT`` and ``MKL_DYNAMIC=FALSE`` unless MKL_CBWR is set.

    Intel MKL picks matrix-product kernels by memory alignment, and its thread count by machine
    load, unless told otherwise; two CPU runs of one training then drift apart in the last bits (and
    a resumed run would not end with the uninterrupted run's parameters). MKL reads these settings
    from the environment when the process starts; setting them later has no effect, hence the
    restart. Set MKL_CBWR yourself (e.g. ``AUTO``) to opt out.
    """
    if "MKL_CBWR" in os.environ or os.name != "posix":  # Windows' execv starts a new process and returns
        return
    os.environ["MKL_CBWR"] = "AUTO,STRICT"
    os.environ.setdefault("MKL_DYNAMIC", "FALSE")
    try:
        os.execv(sys.executable, [sys.executable, "-m", "mvfan", *argv])
    except OSError:
        pass  # no restart possible: train anyway, reproducible only to the last bits


def main(argv: Optional[Sequence[str]] = None) -> int:
    if argv is None and sys.argv[1:2] and sys.argv[1] in _TRAINING_COMMANDS:
        _reproducible_process(sys.argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "run", None) is None:
        parser.print_help()
        return 2
    if args.command in _MODEL_COMMANDS:
        from mvfan.engine.memory import retain_freed_memory

        retain_freed_memory()
    from mvfan.reliability import Interrupted, stop_on_signals

    try:
        # The first SIGINT or SIGTERM ends the command (training: at the next step boundary, saved).
        with stop_on_signals():
            return args.run(args)
    except MvfanError as err:
        print(f"mvfan {args.command}: error: {err}", file=sys.stderr)
        return 2
    except Interrupted as err:
        kept = "".join(f"; {note}" for note in err.notes)
        print(f"mvfan {args.command}: interrupted by {err.name}{kept}", file=sys.stderr)
        return err.status
    except KeyboardInterrupt:
        print(f"mvfan {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as err:
        if err.errno not in _DISK_ERRORS:
            raise
        # A write that no writer of mvfan names itself (they all should): still one line, not a traceback.
        print(f"mvfan {args.command}: error: cannot write {err.filename or 'a file'}: {err.strerror}", file=sys.stderr)
        return 2

