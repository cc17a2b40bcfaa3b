# The detector's sizes, loss weights and decoding, shared by every model config; each config adds
# its ablation switches and its dataset's anchors (parts/vod_anchors.yaml, parts/astyx_anchors.yaml).
# A part of the built-in configs, not a config by itself; docs/config.md.

model:
  # Anchor yaws (rad), the same for every class.
  anchor_rotations: [0.0, pi/2]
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
  # The baseline's details (docs/results.md measures each): the yaw's sine residual in L_loc (true,
  # OpenPCDet) or a separate L_dir weighted weight_dir (false, Eq. loss_total read literally); losses
  # divided by the batch's positives (batch) or each frame's (frame, OpenPCDet); the PFN BatchNorm over the
  # kept points (points) or every padded slot (slots, OpenPCDet); BEV decoration with z - centre_z (OpenPCDet).
  yaw_in_loc: false
  loss_normalize: batch
  pfn_norm: points
  pfn_z_centre: false
  # Attention (the Positional Map and the radar assisted blocks): logits q.k / sqrt(d) as the paper writes
  # them (dot) or cosine (q, k L2-normalised, a learnable temperature in [0.1, 10]); the Positional Map's
  # output w @ F (false, the paper) or F + gamma (w @ F) with a learnable gamma from 0 (true).
  attention_logits: dot
  pm_residual: false
  # Decoding: score threshold, rotated NMS (BEV IoU, per class), boxes kept before / after NMS.
  score_threshold: 0.1
  nms_iou_threshold: 0.01
  nms_pre_max: 1000
  max_detections: 500
