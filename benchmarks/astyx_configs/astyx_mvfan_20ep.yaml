# astyx_mvfan with a 20-epoch one-cycle schedule on dev_train, validated every 2 epochs on dev_val
# (docs/results.md, "Twenty epochs"): the paper's recipe otherwise, at the batch of the 2-epoch runs and the
# built-in precision (auto: bf16 where the CPU computes it natively, fp32 elsewhere; a resumed run keeps it).
# The baseline's details as the built-in config has them. data.root is left empty: pass --data-root.
base: astyx_mvfan

data:
  # The development split of docs/results.md.
  train_split: dev_train
  val_split: dev_val

train:
  # 20 of the paper's 80 epochs: 2.5 h at two threads on the AMX CPU (measured), more on others; resumable (--resume).
  epochs: 20
  batch_size: 4
  eval_every_epochs: 2
  precise_bn_batches: 4
