# Ablation PP + MV (multi-view features with the Positional Map; no FA) on Astyx HiRes2019, radar only.
# Every field is written out; `mvfan` refuses unknown keys. See docs/config.md.

data:
  # Dataset format: vod or astyx.
  dataset: astyx
  # Point columns of radar_6455/*.txt: x, y, z (m, radar frame), v_r radial velocity (m/s),
  # mag reflected power (magnitude).
  point_features: [x, y, z, v_r, mag]
  # Radar-assisted features R of the paper (Astyx has no ego-compensated velocity).
  radar_features: [v_r, mag]
  # Detected and evaluated classes, in the order of the head's outputs.
  classes: [Car]
  # Point range = BEV range: x_min, y_min, z_min, x_max, y_max, z_max (m). Points outside are dropped.
  point_range_m: [0.0, -39.68, -3.0, 99.84, 39.68, 1.0]
  # Dataset root: the Astyx dataset folder. Empty: given on the command line.
  root: ""
  # Astyx frames are single scans: must be 1.
  num_scans: 1
  # Split names (files listing frame ids; the paper's 75/25 split).
  train_split: train
  val_split: val
  # VoD only; the Astyx recipe uses every point in range.
  camera_view_filter: false
  # No feature normalisation.
  feature_norm: {}

grid:
  # Cylinder range: rho_min, phi_min, z_min, rho_max, phi_max, z_max (m, rad, m);
  # phi = atan2(y, x) + pi/2, so the forward half-plane is [0, pi].
  cylinder_range: [0.0, 0.0, -3.0, 100.6, pi, 1.0]
  # Cylinder cell: rho (m), phi (rad), z (m). One rho cell; 1280 x 100 (phi x z) pillars.
  cylinder_cell: [100.6, pi/1280, 0.04]
  # BEV cell: x, y, z (m) over data.point_range_m; 624 x 496 pillars.
  bev_cell_m: [0.16, 0.16, 4.0]

augment:
  # Probability of a flip about the x axis (y -> -y, yaw -> -yaw).
  flip_y_prob: 0.5
  # Global scaling factor range of positions and boxes (velocities unchanged).
  scale_range: [0.95, 1.05]
  # Shuffle the order of each frame's points.
  shuffle_points: true

model:
  # Ablation switches (paper Tables 4 and 5; docs/design.md). positional_map needs multi_view.
  multi_view: true
  positional_map: true
  radar_assisted: false
  # Anchors per class of data.classes: (l, w, h) in metres, and the z of the anchor centre:
  # median Car centre z of the 410 Astyx train frames (mean 0.81).
  anchor_sizes_m: [[4.14, 1.78, 1.6]]
  anchor_z_m: [0.6]
  anchor_rotations: [0.0, pi/2]
  # Target assignment on BEV IoU: positive at or above matched_iou, background below unmatched_iou.
  matched_iou: [0.6]
  unmatched_iou: [0.45]
  # Pillar feature nets and the per-view ResNets (one BasicBlock per stride).
  max_points_per_pillar: 10
  pfn_channels: 64
  view_channels: 64
  view_strides: [1, 2, 4]
  # kNN centres (Positional Map and radar blocks) and the positional-encoding width d.
  knn_k: 16
  pm_channels: 64
  # Radar Feature Assisted backbone: blocks (each doubles the width) and the FPS keep ratio.
  fa_blocks: 3
  fa_sample_ratio: 0.5
  # PointPillars 2D backbone.
  backbone_layer_nums: [3, 5, 5]
  backbone_layer_strides: [2, 2, 2]
  backbone_filters: [64, 128, 256]
  backbone_upsample_strides: [1, 2, 4]
  backbone_upsample_filters: [128, 128, 128]
  # L_total = cls L_cls + ax L_ax + loc L_loc + dir L_dir + dir_cls (direction classifier).
  weight_cls: 1.0
  weight_ax: 1.0
  weight_loc: 2.0
  weight_dir: 0.2
  weight_dir_cls: 0.2
  # Decoding: score threshold, rotated NMS (BEV IoU, per class), boxes kept before / after NMS.
  score_threshold: 0.1
  nms_iou_threshold: 0.01
  nms_pre_max: 1000
  max_detections: 500

train:
  # The paper's recipe (Sec. 4.3): AdamW, one-cycle schedule, 80 epochs, batch 8, gradient clip 10.
  epochs: 80
  # Stop after this many optimizer steps (0: no cap); the schedule then spans the capped run.
  max_steps: 0
  # Frames per optimizer step over all processes; micro_batch_size > 0 accumulates gradients
  # over micro-batches of that many frames (0: the whole per-process batch at once).
  batch_size: 8
  micro_batch_size: 0
  # Peak learning rate, AdamW weight decay, global gradient-norm clip (0: none).
  lr: 0.003
  weight_decay: 0.01
  grad_clip_norm: 10.0
  # One-cycle shape: warm-up share, start at lr / div_factor, end at lr / div_factor / final_div_factor;
  # beta1 cycles between momentum_range (base, max) against the learning rate.
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  momentum_range: [0.85, 0.95]
  # fp32, bf16 (autocast; fast on CPUs with AMX and on recent GPUs) or fp16 (CUDA AMP).
  precision: fp32
  # DataLoader workers per process; seed of weights, frame order and augmentations.
  num_workers: 2
  seed: 0
  # Validate every N epochs (0: only at the end; the run always validates after its last step).
  eval_every_epochs: 5
  # Resumable checkpoint every N steps as well as at epoch ends (0: epoch ends only).
  checkpoint_every_steps: 200
  # Training record (losses, lr) every N steps.
  log_every_steps: 10
  # Recompute BatchNorm statistics over N training micro-batches before each validation (0: off).
  precise_bn_batches: 16
  # Validation figure that picks checkpoints/best.pt; empty: the dataset's headline
  # (VoD entire_area.mAP.3d.r11, Astyx moderate.Car.3d.r11).
  best_metric: ""
  # Frames the start-up check finds unusable (listed twice, files missing or unreadable): false stops
  # with the list, true trains and validates on the other frames (mvfan train --skip-bad-frames).
  # Frames without points or labels are legitimate radar data and always take part.
  skip_bad_frames: false
  # Steps with a non-finite loss or gradient skip their update; stop (checkpoint saved) after this
  # many in a row (0: never stop).
  max_nonfinite_steps: 20
