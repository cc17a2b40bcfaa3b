data:
  dataset: vod
  point_features: [x, y, z, rcs, v_r, v_r_comp, time]
  radar_features: [v_r_comp, v_r, rcs]
  classes: [Car, Pedestrian, Cyclist]
  point_range_m: [0.0, -25.6, -3.0, 51.2, 25.6, 2.0]
  root: ''
  num_scans: 1
  train_split: train
  val_split: val
  camera_view_filter: true
  feature_norm:
    rcs: [-13.0, 14.0]
    v_r: [-3.0, 8.0]
    v_r_comp: [-0.1, 6.0]
  feature_norm_from_train: []
grid:
  cylinder_range: [0.0, 0.0, -3.0, 72.4, 3.141592653589793, 2.0]
  cylinder_cell: [72.4, 0.002454369260617026, 0.05]
  bev_cell_m: [0.16, 0.16, 5.0]
augment:
  flip_y_prob: 0.5
  scale_range: [0.95, 1.05]
  shuffle_points: true
  gt_sampling: false
  gt_sampling_classes: [Car]
  gt_sampling_num: 15
  gt_sampling_min_points: 5
  gt_sampling_prob: 1.0
train:
  epochs: 80
  max_steps: 0
  batch_size: 8
  micro_batch_size: 0
  optimizer: adamw
  lr: 0.003
  weight_decay: 0.01
  grad_clip_norm: 10.0
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  momentum_range: [0.85, 0.95]
  precision: auto
  kernels: auto
  num_workers: 2
  seed: 0
  eval_every_epochs: 5
  checkpoint_every_steps: 200
  log_every_steps: 10
  precise_bn_batches: 16
  best_metric: ''
  eval_protocol: ''
  skip_bad_frames: false
  max_nonfinite_steps: 20
  diagnostics_frames: 2
