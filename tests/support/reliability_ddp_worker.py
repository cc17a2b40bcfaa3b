"""Two gloo ranks where only rank 1 sees a non-finite loss at step 2; run by tests/test_reliability_ddp.py.

Usage: reliability_ddp_worker.py DATA_ROOT OUT_DIR. The poisoned loss term is detached, so the
gradients stay finite on both ranks: only the reduced flag can make rank 0 skip the step too.
Writes OUT_DIR/rank<r>.pt (the parameters; BatchNorm statistics are each rank's own between
validations) and OUT_DIR/rank<r>.json (skipped steps).
"""

import dataclasses
import json
import sys
from pathlib import Path

import torch

from mvfan.config import load_config
from mvfan.engine.distributed import barrier, setup, teardown
from mvfan.engine.run_state import prepare_run_dir
from mvfan.engine.trainer import RunOptions, Trainer

from engine_helpers import TINY


def main(data_root: str, out: str) -> None:
    ctx = setup("cpu")
    cfg = load_config("vod_mvfan", TINY + ["train.max_steps=3"])
    run = Path(out) / "run"
    if ctx.is_main:
        prepare_run_dir(run, overwrite=True)
    barrier(ctx)
    trainer = Trainer(cfg, run, RunOptions(data_root=data_root, progress=False, validate=False), ctx)
    real_loss = trainer.model.loss

    def loss(output, batch):
        losses = real_loss(output, batch)
        if ctx.rank == 1 and trainer.step + 1 == 2:
            return dataclasses.replace(losses, cls=torch.tensor(float("nan")))
        return losses

    trainer.model.loss = loss
    summary = trainer.run()
    params = {k: v.detach() for k, v in trainer.model.named_parameters()}
    torch.save(params, Path(out) / f"rank{ctx.rank}.pt")
    (Path(out) / f"rank{ctx.rank}.json").write_text(json.dumps({"skipped_steps": summary.skipped_steps}))
    teardown(ctx)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
