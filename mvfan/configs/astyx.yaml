# Astyx HiRes2019, radar only: data, grids (the paper's Table 1) and augmentation; alone for simulate / inspect.
# The base of the Astyx model configs (astyx_*); every field is written out. See docs/config.md.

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
  # No fixed feature normalisation.
  feature_norm: {}
  # Columns whose (mean, std) mvfan train measures on the training split when a run starts (the run's
  # resolved config then holds them in feature_norm); none here.
  feature_norm_from_train: []

grid:
  # Cylinder range: rho_min, phi_min, z_min, rho_max, phi_max, z_max (m, rad, m);
  # phi = atan2(y, x) + pi/2, so the forward half-plane is [0, pi].
  cylinder_range: [0.0, 0.0, -3.0, 100.6, pi, 1.0]
  # Cylinder cell: rho (m), phi (rad), z (m). One rho cell; 1280 x 100 (phi x z) pillars.
  cylinder_cell: [100.6, pi/1280, 0.04]
  # BEV cell: x, y, z (m) over data.point_range_m; 624 x 496 pillars on the Astyx range.
  bev_cell_m: [0.16, 0.16, 4.0]

augment:
  # Probability of a flip about the x axis (y -> -y, yaw -> -yaw).
  flip_y_prob: 0.5
  # Global scaling factor range of positions and boxes (velocities unchanged).
  scale_range: [0.95, 1.05]
  # Shuffle the order of each frame's points.
  shuffle_points: true
  # Ground-truth database sampling (OpenPCDet's gt_sampling): off, as in the paper, which trains with flip and
  # scaling only (Doppler is relative to the ego motion of the frame it was measured in). When on, objects of
  # other training frames are pasted where they were recorded until a frame holds gt_sampling_num of each class.
  gt_sampling: false
  # Classes pasted (must be in data.classes when gt_sampling is on).
  gt_sampling_classes: [Car]
  # Target objects of each pasted class per frame; candidates overlapping a box (BEV IoU > 0) are dropped.
  gt_sampling_num: 15
  # Objects with fewer points inside their box stay out of the database.
  gt_sampling_min_points: 5
  # Probability of sampling a frame at all.
  gt_sampling_prob: 1.0
