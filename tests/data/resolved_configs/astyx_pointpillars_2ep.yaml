data:
  dataset: astyx
  point_features: [x, y, z, v_r, mag]
  radar_features: [v_r, mag]
  classes: [Car]
  point_range_m: [0.0, -39.68, -3.0, 99.84, 39.68, 1.0]
  root: ''
  num_scans: 1
  train_split: dev_train
  val_split: dev_val
  camera_view_filter: false
  feature_norm: {}
  feature_norm_from_train: []
grid:
  cylinder_range: [0.0, 0.0, -3.0, 100.6, 3.141592653589793, 1.0]
  cylinder_cell: [100.6, 0.002454369260617026, 0.04]
  bev_cell_m: [0.16, 0.16, 4.0]
augment:
  flip_y_prob: 0.5
  scale_range: [0.95, 1.05]
  shuffle_points: true
  gt_sampling: false
  gt_sampling_classes: [Car]
  gt_sampling_num: 15
  gt_sampling_min_points: 5
  gt_sampling_prob: 1.0
model:
  multi_view: false
  positional_map: false
  radar_assisted: false
  anchor_sizes_m:
  - [4.14, 1.78, 1.6]
  anchor_z_m: [0.6]
  matched_iou: [0.6]
  unmatched_iou: [0.45]
  anchor_rotations: [0.0, 1.5707963267948966]
  max_points_per_pillar: 10
  pfn_channels: 64
  view_channels: 64
  view_strides: [1, 2, 4]
  knn_k: 16
  pm_channels: 64
  fa_blocks: 3
  fa_sample_ratio: 0.5
  backbone_layer_nums: [3, 5, 5]
  backbone_layer_strides: [2, 2, 2]
  backbone_filters: [64, 128, 256]
  backbone_upsample_strides: [1, 2, 4]
  backbone_upsample_filters: [128, 128, 128]
  weight_cls: 1.0
  weight_ax: 1.0
  weight_loc: 2.0
  weight_dir: 0.2
  weight_dir_cls: 0.2
  yaw_in_loc: false
  loss_normalize: batch
  pfn_norm: points
  pfn_z_centre: false
  attention_logits: dot
  pm_residual: false
  score_threshold: 0.1
  nms_iou_threshold: 0.01
  nms_pre_max: 1000
  max_detections: 500
train:
  epochs: 2
  max_steps: 0
  batch_size: 4
  micro_batch_size: 0
  optimizer: adamw
  lr: 0.003
  weight_decay: 0.01
  grad_clip_norm: 10.0
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  momentum_range: [0.85, 0.95]
  precision: bf16
  kernels: auto
  num_workers: 2
  seed: 0
  eval_every_epochs: 1
  checkpoint_every_steps: 200
  log_every_steps: 10
  precise_bn_batches: 4
  best_metric: ''
  eval_protocol: ''
  skip_bad_frames: false
  max_nonfinite_steps: 20
  diagnostics_frames: 2
