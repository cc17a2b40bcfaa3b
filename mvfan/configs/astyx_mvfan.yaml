# MVFAN (the paper's full model: MV + Positional Map + FA) on Astyx HiRes2019, radar only.
# The Astyx data, grids and anchors, the shared detector sizes and the paper's recipe, with this row's
# switches; `mvfan config astyx_mvfan` prints it whole, `mvfan config astyx_mvfan --diff astyx_pointpillars` what the baseline turns off.
base: [astyx, parts/astyx_anchors.yaml, parts/model.yaml, parts/recipe.yaml]

model:
  # Ablation switches (paper Tables 4 and 5; docs/design.md). positional_map needs multi_view.
  multi_view: true
  positional_map: true
  radar_assisted: true
