# Screening (docs/results.md, "Screening at 8 epochs"): astyx_mvfan on the 8-epoch screening schedule, with the training details together.
# A complete 8-epoch one-cycle schedule on dev_train (704 steps of batch 4), validated every 2 epochs on
# dev_val. data.root is left empty: pass --data-root.
base: astyx_mvfan

data:
  train_split: dev_train
  val_split: dev_val
  # Doppler and magnitude normalised by their dev_train mean and std, measured when the run starts.
  feature_norm_from_train: [v_r, mag]

model:
  # The yaw's sine residual inside L_loc (weight 2), as every config of the authors' code has it.
  yaw_in_loc: true

train:
  epochs: 8
  batch_size: 4
  eval_every_epochs: 2
  precise_bn_batches: 4
  # OpenPCDet's adam_onecycle: AdamW's update with beta2 0.99.
  optimizer: adam_onecycle
