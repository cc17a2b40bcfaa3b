"""Trains the tiny MVFAN for a few steps; run by tests/test_ddp.py under torchrun (2 ranks) or alone.

Usage: ddp_worker.py DATA_ROOT OUT_DIR MICRO_BATCH. Writes OUT_DIR/rank<r>.pt (that rank's model
state), and on rank 0 OUT_DIR/run/ (metrics.jsonl) and OUT_DIR/val.json (the final validation).
"""

import json
import sys
from pathlib import Path

import torch

from mvfan.config import load_config
from mvfan.engine.distributed import barrier, setup, teardown
from mvfan.engine.trainer import RunOptions, Trainer, prepare_run_dir

from engine_helpers import TINY


def main(data_root: str, out: str, micro: int) -> None:
    ctx = setup("cpu")
    cfg = load_config("vod_mvfan", TINY + ["train.max_steps=3", f"train.micro_batch_size={micro}"])
    run = Path(out) / "run"
    if ctx.is_main:
        prepare_run_dir(run, overwrite=True)
    barrier(ctx)
    trainer = Trainer(cfg, run, RunOptions(data_root=data_root, progress=False), ctx)
    summary = trainer.run()
    torch.save(trainer.model.state_dict(), Path(out) / f"rank{ctx.rank}.pt")
    if ctx.is_main:
        (Path(out) / "val.json").write_text(json.dumps(summary.final.metrics))
        (Path(out) / "world.json").write_text(json.dumps({"world_size": ctx.world_size, "threads": torch.get_num_threads()}))
    teardown(ctx)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
