# Ablation PP + MV (multi-view features with the Positional Map; no FA) on View-of-Delft, radar only.
# The VoD data, grids and anchors, the shared detector sizes and the paper's recipe, with this row's
# switches; `mvfan config vod_pp_mv` prints it whole, `mvfan config vod_mvfan --diff vod_pp_mv` what it changes.
base: [vod, parts/vod_anchors.yaml, parts/model.yaml, parts/recipe.yaml]

model:
  # Ablation switches (paper Tables 4 and 5; docs/design.md). positional_map needs multi_view.
  multi_view: true
  positional_map: true
  radar_assisted: false
