"""The options several commands share, each declared here once; a command passes its own help text.

Each helper adds one option to a subcommand's parser, as ``argparse`` would; the help texts stay
each command's own (``mvfan train --overwrite`` starts a run afresh, ``mvfan predict --overwrite``
replaces detection files).
"""

from __future__ import annotations

import argparse
from typing import Optional

from mvfan.config.dataset_names import PROTOCOLS

__all__ = [
    "DATASETS", "add_checkpoint_inputs", "add_data_root", "add_dataset", "add_no_progress", "add_overwrite", "add_runtime_options",
]

# The datasets (on-disk formats and evaluation protocols) the commands read and write: the names of
# mvfan.config.dataset_names, so that the parser is built without loading any dataset.
DATASETS = tuple(PROTOCOLS)


def add_dataset(p: argparse.ArgumentParser, *, required: bool = False, help: Optional[str] = None) -> None:
    p.add_argument("--dataset", choices=DATASETS, required=required, help=help)


def add_data_root(p: argparse.ArgumentParser, *, required: bool = False, help: Optional[str] = None) -> None:
    p.add_argument("--data-root", required=required, help=help)


def add_overwrite(p: argparse.ArgumentParser, *, help: Optional[str] = None) -> None:
    p.add_argument("--overwrite", action="store_true", help=help)


def add_no_progress(p: argparse.ArgumentParser, *, help: Optional[str] = "no progress bar") -> None:
    p.add_argument("--no-progress", action="store_true", help=help)


def add_runtime_options(p: argparse.ArgumentParser) -> None:
    """How a checkpoint is run (none of these change which model is run)."""
    p.add_argument("--batch-size", type=int, default=8, help="frames per forward pass (default 8)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or mps (default: CUDA when available, else CPU)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="auto (default): bf16 where this machine computes it natively (AMX or AVX512-BF16 CPUs, "
                   "bf16 GPUs), else fp32")
    add_backend(p)
    add_no_progress(p)


BACKENDS = ("torch", "onnxruntime", "openvino")


def add_backend(p: argparse.ArgumentParser) -> None:
    """Which runtime runs the network (docs/deploy.md)."""
    p.add_argument("--backend", choices=BACKENDS,
                   help="torch (the default for a checkpoint), onnxruntime (the default for an exported .onnx file) or openvino "
                   "(the default for an .xml file); a checkpoint run by onnxruntime or openvino is exported in memory first. "
                   "The exported backends run on the CPU, ONNX Runtime in fp32, OpenVINO in fp32 or bf16 "
                   "(needs pip install 'mvfan[deploy]')")


def add_checkpoint_inputs(p: argparse.ArgumentParser) -> None:
    """The checkpoint to run, the split it runs on, and how (predict, visualize)."""
    p.add_argument("--checkpoint", help="checkpoint file (RUN_DIR/checkpoints/best.pt or last.pt), or a model exported by `mvfan export` "
                   "(.onnx, OpenVINO .xml); the model is rebuilt from it alone")
    add_data_root(p, help="dataset root (default: data.root of the checkpoint's config)")
    p.add_argument("--split", default="val", help="split to run on (default val)")
    add_runtime_options(p)
