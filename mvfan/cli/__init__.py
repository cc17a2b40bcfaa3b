"""The `mvfan` command line (also `python -m mvfan`): the parser, and how a command ends.

One module per command family (data, configs, train, inference, bench), the options they share in
:mod:`mvfan.cli.args`.

Every error caused by user input is an MvfanError: it is printed as one line without a
traceback and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
from typing import Optional, Sequence

from mvfan import __version__
from mvfan.cli import bench, configs, data, inference, train
from mvfan.errors import MvfanError

__all__ = ["build_parser", "main"]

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mvfan", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"mvfan {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    # In the order `mvfan --help` and argparse's choices have always listed them.
    for add in (data.add_simulate, data.add_inspect, configs.add_configs, train.add_train, inference.add_predict,
                inference.add_visualize, train.add_demo, train.add_export, inference.add_evaluate, data.add_perturb, bench.add_bench):
        add(sub)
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
