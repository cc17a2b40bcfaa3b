# The anchors and target assignment of the Astyx class (data.classes of astyx.yaml).
# A part of the built-in configs, not a config by itself; docs/config.md.

model:
  # Anchors per class of data.classes: (l, w, h) in metres, and the z of the anchor centre:
  # median Car centre z of the 410 Astyx train frames (mean 0.81).
  anchor_sizes_m: [[4.14, 1.78, 1.6]]
  anchor_z_m: [0.6]
  # Target assignment on BEV IoU: positive at or above matched_iou, background below unmatched_iou.
  matched_iou: [0.6]
  unmatched_iou: [0.45]
