# astyx_pp_mv as benchmarks/astyx.py trained it on the 2-core CPU (docs/results.md): the built-in config with
# 2 epochs of dev_train, batch 4, bf16, validation every epoch on dev_val, BatchNorm recomputed over 4 batches.
# data.root is left empty: pass --data-root. train.seed is set per run (benchmarks/astyx.py --seeds).
base: astyx_pp_mv

data:
  # The development split of docs/results.md.
  train_split: dev_train
  val_split: dev_val

train:
  # What the 2-core CPU allowed.
  epochs: 2
  batch_size: 4
  precision: bf16
  eval_every_epochs: 1
  precise_bn_batches: 4
