# PointPillars baseline (all radar features into the PFN; no MV, no FA) on Astyx HiRes2019, radar only.
# The Astyx data, grids and anchors, the shared detector sizes and the paper's recipe, with this row's
# switches; `mvfan config astyx_pointpillars` prints it whole, `mvfan config astyx_mvfan --diff astyx_pointpillars` what it changes.
base: [astyx, parts/astyx_anchors.yaml, parts/model.yaml, parts/recipe.yaml]

model:
  # Ablation switches (paper Tables 4 and 5; docs/design.md). positional_map needs multi_view.
  multi_view: false
  positional_map: false
  radar_assisted: false
