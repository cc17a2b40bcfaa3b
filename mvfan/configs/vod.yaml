# View-of-Delft (VoD), radar only: data, grids (the paper's Table 1) and augmentation; alone for simulate / inspect.
# The base of the VoD model configs (vod_*, demo); every field is written out. See docs/config.md.

data:
  # Dataset format: vod or astyx.
  dataset: vod
  # Point columns as stored in radar/velodyne/*.bin (float32 x N x 7); x, y, z in metres, radar frame.
  # rcs: radar cross-section (dBsm); v_r: relative radial velocity (m/s); v_r_comp: ego-motion
  # compensated radial velocity (m/s); time: scan index (0 = current scan).
  point_features: [x, y, z, rcs, v_r, v_r_comp, time]
  # Radar-assisted features R of the paper: absolute Doppler, relative Doppler, reflectivity.
  radar_features: [v_r_comp, v_r, rcs]
  # Detected and evaluated classes, in the order of the head's outputs.
  classes: [Car, Pedestrian, Cyclist]
  # Point range = BEV range: x_min, y_min, z_min, x_max, y_max, z_max (m). Points outside are dropped.
  point_range_m: [0.0, -25.6, -3.0, 51.2, 25.6, 2.0]
  # Dataset root: the folder holding ImageSets/ and training/, or the VoD top folder
  # (then num_scans picks radar, radar_3frames or radar_5frames). Empty: given on the command line.
  root: ""
  # Accumulated radar scans: 1, 3 or 5.
  num_scans: 1
  # Split names (files listing frame ids).
  train_split: train
  val_split: val
  # Keep only points that project into the camera image (the VoD PointPillars recipe).
  camera_view_filter: true
  # Per-column (mean, std) normalisation from the VoD recipe; x, y, z and time stay unnormalised.
  feature_norm:
    rcs: [-13.0, 14.0]
    v_r: [-3.0, 8.0]
    v_r_comp: [-0.1, 6.0]
  # Columns whose (mean, std) mvfan train measures on the training split instead; none here.
  feature_norm_from_train: []

grid:
  # Cylinder range: rho_min, phi_min, z_min, rho_max, phi_max, z_max (m, rad, m);
  # phi = atan2(y, x) + pi/2, so the forward half-plane is [0, pi].
  cylinder_range: [0.0, 0.0, -3.0, 72.4, pi, 2.0]
  # Cylinder cell: rho (m), phi (rad), z (m). One rho cell; 1280 x 100 (phi x z) pillars.
  cylinder_cell: [72.4, pi/1280, 0.05]
  # BEV cell: x, y, z (m) over data.point_range_m; 320 x 320 pillars on the VoD range.
  bev_cell_m: [0.16, 0.16, 5.0]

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
