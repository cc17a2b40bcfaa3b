# The anchors and target assignment of the View-of-Delft classes (data.classes of vod.yaml).
# A part of the built-in configs, not a config by itself; docs/config.md.

model:
  # Anchors per class of data.classes: (l, w, h) in metres, and the z of the anchor centre:
  # object bottoms sit near z = -0.7 m in the VoD radar frame; centre = bottom + h / 2.
  anchor_sizes_m: [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]
  anchor_z_m: [0.08, 0.165, 0.165]
  # Target assignment on BEV IoU: positive at or above matched_iou, background below unmatched_iou.
  matched_iou: [0.6, 0.5, 0.5]
  unmatched_iou: [0.45, 0.35, 0.35]
