# astyx_pointpillars_2ep.yaml with ground-truth database sampling on (augment.gt_sampling, docs/config.md): up to
# 15 cars per frame pasted from other dev_train frames where they were recorded, as OpenPCDet's Astyx configs train.
# docs/results.md has its result ("The baseline's details, measured"). data.root is left empty: pass --data-root.
base: astyx_pointpillars

data:
  # The development split of docs/results.md.
  train_split: dev_train
  val_split: dev_val

augment:
  # Paste cars of other training frames (gt_sampling_classes, gt_sampling_num, gt_sampling_min_points as in astyx.yaml).
  gt_sampling: true

train:
  # What the 2-core CPU allowed.
  epochs: 2
  batch_size: 4
  precision: bf16
  eval_every_epochs: 1
  precise_bn_batches: 4
