# Screening (docs/results.md, "Screening at 8 epochs"): astyx_pointpillars on the 8-epoch screening schedule, as the built-in config has it.
# A complete 8-epoch one-cycle schedule on dev_train (704 steps of batch 4), validated every 2 epochs on
# dev_val. data.root is left empty: pass --data-root.
base: astyx_pointpillars

data:
  train_split: dev_train
  val_split: dev_val

train:
  epochs: 8
  batch_size: 4
  eval_every_epochs: 2
  precise_bn_batches: 4
