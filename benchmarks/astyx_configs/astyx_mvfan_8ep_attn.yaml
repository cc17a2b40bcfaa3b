# Screening (docs/results.md, "Screening at 8 epochs"): astyx_mvfan on the 8-epoch screening schedule, with the attention options together.
# A complete 8-epoch one-cycle schedule on dev_train (704 steps of batch 4), validated every 2 epochs on
# dev_val. data.root is left empty: pass --data-root.
base: astyx_mvfan

data:
  train_split: dev_train
  val_split: dev_val

model:
  # Bounded cosine logits with a learnable temperature in every attention map; the Positional Map
  # as a residual F + gamma (w @ F), gamma from 0.
  attention_logits: cosine
  pm_residual: true

train:
  epochs: 8
  batch_size: 4
  eval_every_epochs: 2
  precise_bn_batches: 4
