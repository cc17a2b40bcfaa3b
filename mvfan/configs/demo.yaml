# MVFAN at reduced size (25.6 m x 25.6 m, narrow layers) for `mvfan demo`: minutes of training on a CPU.
# vod_mvfan's bases with a quarter of the area, every width halved or quartered and a demo-sized run;
# `mvfan config demo` prints it whole, `mvfan config vod_mvfan --diff demo` what it changes.
base: [vod, parts/vod_anchors.yaml, parts/model.yaml, parts/recipe.yaml]

data:
  # Demo: half the VoD range in x and y (a quarter of the area), 160 x 160 BEV pillars.
  # Point range = BEV range: x_min, y_min, z_min, x_max, y_max, z_max (m). Points outside are dropped.
  point_range_m: [0.0, -12.8, -3.0, 25.6, 12.8, 2.0]

grid:
  # Cylinder range: rho_min, phi_min, z_min, rho_max, phi_max, z_max (m, rad, m); demo: rho up to the
  # corner of the smaller BEV range.
  cylinder_range: [0.0, 0.0, -3.0, 36.2, pi, 2.0]
  # Cylinder cell: rho (m), phi (rad), z (m). Demo: one rho cell; 320 x 25 (phi x z) pillars.
  cylinder_cell: [36.2, pi/320, 0.2]

model:
  # MVFAN: every part on (paper Tables 4 and 5; docs/design.md).
  multi_view: true
  positional_map: true
  radar_assisted: true
  # Demo: every width halved or quartered.
  pfn_channels: 32
  view_channels: 32
  pm_channels: 32
  backbone_layer_nums: [1, 2, 2]
  backbone_filters: [32, 64, 128]
  backbone_upsample_filters: [64, 64, 64]

train:
  # Demo: a run of 600 steps of batch 4 (the schedule spans them), validation only at the end,
  # frames loaded in the main process.
  max_steps: 600
  batch_size: 4
  num_workers: 0
  eval_every_epochs: 0
