"""The dataset commands: simulate, inspect and perturb."""

from __future__ import annotations

import argparse
import json
import sys

from mvfan.cli.args import DATASETS, add_data_root, add_dataset, add_no_progress, add_overwrite
from mvfan.errors import MvfanError

__all__ = ["add_inspect", "add_perturb", "add_simulate"]


def add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a simulated VoD- or Astyx-format dataset",
        description="Simulate radar scenes (ego vehicle, road users, static world, clutter) and write them "
        "in the exact on-disk format of View-of-Delft or Astyx HiRes2019, so the real loaders read them. "
        "Prints the mean points per frame and the share of moving points at the end.",
    )
    p.add_argument("--format", choices=DATASETS, required=True, help="on-disk format to write")
    p.add_argument("--out", required=True, help="output folder (created; must be empty unless --overwrite)")
    p.add_argument("--frames", type=int, default=100, help="number of frames (default 100)")
    p.add_argument("--scans", type=int, choices=(1, 3, 5), default=1, help="accumulated radar scans per frame (VoD only; default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed; each frame has its own stream (default 0)")
    p.add_argument("--val-fraction", type=float, default=0.2, help="share of frames listed in ImageSets/val.txt (default 0.2)")
    add_overwrite(p, help="replace an existing non-empty output folder")
    add_no_progress(p)
    p.set_defaults(run=run_simulate)


def run_simulate(args: argparse.Namespace) -> int:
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


def add_inspect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise a dataset split or show one frame",
        description="Summarise a split (frames, points per frame, objects per class, frames without points "
        "or labels) or, with --frame, list one frame's points and boxes in the radar frame "
        "(x forward, y left, z up; boxes as x y z l w h yaw). Check a conversion before you train for days.",
    )
    add_dataset(p, required=True)
    p.add_argument("--root", required=True, help="VoD: the folder holding ImageSets/ and training/ (e.g. .../radar_5frames); "
                   "Astyx: the release folder dataset_astyx_hires2019")
    p.add_argument("--split", default="train", help="split list name (default train)")
    p.add_argument("--scans", type=int, choices=(1, 3, 5), default=1, help="VoD variant when --root is the VoD top folder")
    p.add_argument("--frame", help="show this frame instead of the split summary")
    p.add_argument("--config", help="config whose data.point_range_m defines the detection range (default: the dataset's built-in config)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(run=run_inspect)


def run_inspect(args: argparse.Namespace) -> int:
    from mvfan.config import load_config
    from mvfan.data.inspect import describe_frame, format_frame, format_summary, summarize_split
    from mvfan.datasets import open_dataset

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


def add_perturb(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "perturb",
        help="write perturbed detections from a split's ground truth (to test an evaluation pipeline)",
        description="Write a detection folder from a split's ground truth: each object is kept with probability "
        "1 - miss rate and jittered (centre, size, yaw), with a score that falls with the jitter, plus random false "
        "positives. Works on simulated and real data; deterministic for a seed.",
    )
    add_dataset(p, required=True)
    add_data_root(p, required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--out", required=True, help="output folder (created; must be empty unless --overwrite)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--miss-rate", type=float, default=0.1)
    p.add_argument("--false-positives", type=float, default=1.0, help="mean false positives per frame (default 1)")
    p.add_argument("--center-sigma", type=float, default=0.2, help="centre jitter, metres (default 0.2)")
    add_overwrite(p)
    add_no_progress(p, help=None)
    p.set_defaults(run=run_perturb)


def run_perturb(args: argparse.Namespace) -> int:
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
