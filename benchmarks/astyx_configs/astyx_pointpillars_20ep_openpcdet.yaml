# astyx_pointpillars_20ep.yaml with the four details of OpenPCDet's PointPillars (docs/results.md, "The baseline's
# details"): the yaw's sine residual in L_loc, losses normalised per frame, the PFN BatchNorm over the padded
# pillar slots, and z - centre_z in the BEV decoration. data.root is left empty: pass --data-root.
base: astyx_pointpillars

data:
  # The development split of docs/results.md.
  train_split: dev_train
  val_split: dev_val

model:
  # OpenPCDet's choices (docs/config.md).
  yaw_in_loc: true
  loss_normalize: frame
  pfn_norm: slots
  pfn_z_centre: true

train:
  # 20 of the paper's 80 epochs: what one sitting of the 2-core CPU allows.
  epochs: 20
  batch_size: 4
  precision: bf16
  eval_every_epochs: 2
  precise_bn_batches: 4
