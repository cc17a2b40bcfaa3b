"""Trains the tiny MVFAN for a few steps; run by tests/test_ddp.py under torchrun (2 ranks) or alone.

Usage: ddp_worker.py DATA_ROOT OUT_DIR MICRO_BATCH [wide]. Writes OUT_DIR/rank<r>.pt (that rank's
model state), and on rank 0 OUT_DIR/run/ (metrics.jsonl), OUT_DIR/val.json (the final validation)
and OUT_DIR/world.json. ``wide`` makes every 2D network 16 channels or more, so that it trains
channels_last on the CPU (the tiny config's 8-channel networks keep the default layout).
"""

import json
import sys
from pathlib import Path

import torch

from mvfan.config import load_config
from mvfan.engine.distributed import barrier, setup, teardown
from mvfan.engine.run_state import prepare_run_dir
from mvfan.engine.trainer import RunOptions, Trainer

from engine_helpers import TINY

WIDE = ["model.view_channels=16", "model.pfn_channels=16", "model.backbone_filters=[16,32,32]",
        "model.backbone_upsample_filters=[16,16,16]"]


def main(data_root: str, out: str, micro: int, wide: bool = False) -> None:
    ctx = setup("cpu")
    # Kernels fixed (channels_last where wide enough), so that the runs compared use the same ones.
    cfg = load_config("vod_mvfan", TINY + (WIDE if wide else []) + ["train.max_steps=3", f"train.micro_batch_size={micro}",
                                                                     "train.kernels=native"])
    run = Path(out) / "run"
    if ctx.is_main:
        prepare_run_dir(run, overwrite=True)
    barrier(ctx)
    trainer = Trainer(cfg, run, RunOptions(data_root=data_root, progress=False), ctx)
    channels_last = trainer.model.backbone.channels_last
    summary = trainer.run()
    torch.save(trainer.model.state_dict(), Path(out) / f"rank{ctx.rank}.pt")
    if ctx.is_main:
        (Path(out) / "val.json").write_text(json.dumps(summary.final.metrics))
        (Path(out) / "world.json").write_text(json.dumps({"world_size": ctx.world_size, "threads": torch.get_num_threads(),
                                                          "channels_last": channels_last}))
    teardown(ctx)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:5] == ["wide"])
