"""The config schema: one frozen dataclass per stage, and :class:`Config`, the whole resolved config.

Each top-level section (``data``, ``grid``, ``augment``, ...) maps onto a frozen dataclass; the
generic conversion of :mod:`mvfan.config.convert` builds them strictly from YAML, driven by their
type hints. Checks across a section's fields raise :class:`~mvfan.config.convert.FieldError`.
Derived values (grid shapes, channel counts) are properties of :class:`Config`. A new stage is a
new section. See docs/config.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Literal, Optional, Sequence, Tuple

from mvfan.config.convert import FieldError
from mvfan.config.dataset_names import NUM_SCANS, TITLES, resolve_protocol
from mvfan.errors import MvfanError
from mvfan.structures import GridSpec

__all__ = ["AugmentConfig", "Config", "DataConfig", "GridConfig", "ModelConfig", "TrainConfig"]

# --------------------------------------------------------------------------- stage sections


@dataclass(frozen=True)
class DataConfig:
    """Which dataset is read and how its points are interpreted.

    Attributes:
        dataset: ``"vod"`` (View-of-Delft) or ``"astyx"``.
        point_features: names of the point columns as stored on disk, in order; the first three
            must be ``x, y, z`` (metres, radar frame). VoD: ``x y z rcs v_r v_r_comp time``;
            Astyx: ``x y z v_r mag``.
        radar_features: the radar-assisted features R of the paper, a subset of
            ``point_features`` (VoD: ``v_r_comp v_r rcs``; Astyx: ``v_r mag``).
        classes: detection classes, in the order of the head's outputs.
        point_range_m: ``x_min y_min z_min x_max y_max z_max`` in metres (radar frame); points
            outside are dropped before any view sees them. It is also the BEV grid's range.
        root: dataset root. VoD: the folder holding ``ImageSets/`` and ``training/``, or the VoD
            top folder (then ``num_scans`` picks ``radar``, ``radar_3frames`` or ``radar_5frames``).
        num_scans: VoD only: 1, 3 or 5 accumulated radar scans. Must be 1 for Astyx.
        train_split: name of the training split (a file in the dataset's split folder).
        val_split: name of the validation split.
        camera_view_filter: VoD: keep only points that project into the camera image.
        feature_norm: column -> ``(mean, std)``; the column is replaced by ``(v - mean) / std``.
            Keys must be in ``point_features``; std > 0. Columns not named stay unnormalised.
            The radar-assisted features R are read from the normalised columns, so the radar
            maps of the backbone are normalised with them.
        feature_norm_from_train: columns whose ``(mean, std)`` `mvfan train` measures over the
            training split's points in range (not augmented) when a run starts; the run's resolved
            config (its config.yaml and checkpoints) holds the measured values in ``feature_norm`` and
            this list empty, so a checkpoint carries its normalisation. Keys must be in
            ``point_features`` and not in ``feature_norm``.
    """

    dataset: Literal["vod", "astyx"]
    point_features: Tuple[str, ...]
    radar_features: Tuple[str, ...]
    classes: Tuple[str, ...]
    point_range_m: Tuple[float, float, float, float, float, float]
    root: str = ""
    num_scans: int = 1
    train_split: str = "train"
    val_split: str = "val"
    camera_view_filter: bool = False
    feature_norm: Dict[str, Tuple[float, float]] = field(default_factory=dict)
    feature_norm_from_train: Tuple[str, ...] = ()

    def __post_init__(self) -> None:
        any_dataset = sorted({n for counts in NUM_SCANS.values() for n in counts})
        if self.num_scans not in any_dataset:
            raise FieldError("num_scans", f"must be {_one_of(any_dataset)}, got {self.num_scans}")
        if self.num_scans not in NUM_SCANS[self.dataset]:
            counts = NUM_SCANS[self.dataset]
            has = "single scans only" if counts == (1,) else f"{_one_of(counts)} scans"
            raise FieldError("num_scans", f"{TITLES[self.dataset]} has {has}; must be {_one_of(counts)}, got {self.num_scans}")
        _check_unique("point_features", self.point_features)
        if tuple(self.point_features[:3]) != ("x", "y", "z"):
            raise FieldError("point_features", f"the first three must be x, y, z, got {list(self.point_features[:3])}")
        _check_unique("radar_features", self.radar_features)
        missing = [name for name in self.radar_features if name not in self.point_features]
        if missing:
            raise FieldError("radar_features", f"{missing} not in point_features {list(self.point_features)}")
        if not self.classes:
            raise FieldError("classes", "needs at least one class")
        _check_unique("classes", self.classes)
        _check_range("point_range_m", self.point_range_m, ("x", "y", "z"))
        for name, (_, std) in self.feature_norm.items():
            if name not in self.point_features:
                raise FieldError(f"feature_norm.{name}", f"not in point_features {list(self.point_features)}")
            if std <= 0:
                raise FieldError(f"feature_norm.{name}", f"std must be positive, got {std}")
        _check_unique("feature_norm_from_train", self.feature_norm_from_train)
        for name in self.feature_norm_from_train:
            if name not in self.point_features:
                raise FieldError("feature_norm_from_train", f"{name!r} not in point_features {list(self.point_features)}")
            if name in self.feature_norm:
                raise FieldError("feature_norm_from_train", f"{name!r} is in feature_norm already (give it in one of the two)")


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time augmentation (Sec. 4.3: flip and global scaling only; ground-truth sampling as an option).

    Attributes:
        flip_y_prob: probability of a flip about the x axis (y -> -y, yaw -> -yaw), in [0, 1].
        scale_range: ``(lo, hi)`` range of the global scaling factor of positions and boxes,
            ``0 < lo <= hi``; velocities are not scaled.
        shuffle_points: shuffle the order of each frame's points.
        gt_sampling: paste objects of other training frames into each training frame, where they
            were recorded (OpenPCDet's ``gt_sampling``; mvfan.data.gt_sampling). Off in the paper's
            recipe: Doppler is relative to the ego motion of the frame it was measured in.
        gt_sampling_classes: the classes pasted; each must be in ``data.classes`` when
            ``gt_sampling`` is on.
        gt_sampling_num: target number of objects of each of those classes per frame: a frame with
            ``n`` gets up to ``gt_sampling_num - n`` pasted (fewer where they would overlap a box).
        gt_sampling_min_points: objects with fewer points inside their box stay out of the database.
        gt_sampling_prob: probability of sampling a frame at all, in [0, 1].
    """

    flip_y_prob: float = 0.5
    scale_range: Tuple[float, float] = (0.95, 1.05)
    shuffle_points: bool = True
    gt_sampling: bool = False
    gt_sampling_classes: Tuple[str, ...] = ("Car",)
    gt_sampling_num: int = 15
    gt_sampling_min_points: int = 5
    gt_sampling_prob: float = 1.0

    def __post_init__(self) -> None:
        for key in ("flip_y_prob", "gt_sampling_prob"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise FieldError(key, f"must be in [0, 1], got {getattr(self, key)}")
        lo, hi = self.scale_range
        if not 0.0 < lo <= hi:
            raise FieldError("scale_range", f"needs 0 < lo <= hi, got {list(self.scale_range)}")
        if not self.gt_sampling_classes:
            raise FieldError("gt_sampling_classes", "needs at least one class")
        _check_unique("gt_sampling_classes", self.gt_sampling_classes)
        if self.gt_sampling_num < 1:
            raise FieldError("gt_sampling_num", f"must be >= 1, got {self.gt_sampling_num}")
        if self.gt_sampling_min_points < 0:
            raise FieldError("gt_sampling_min_points", f"must be >= 0, got {self.gt_sampling_min_points}")


@dataclass(frozen=True)
class GridConfig:
    """The two pillar grids (Table 1). Shapes are derived: see :attr:`Config.bev_grid`.

    Attributes:
        cylinder_range: ``rho_min phi_min z_min rho_max phi_max z_max`` (m, rad, m), where
            ``phi = atan2(y, x) + pi/2`` maps the forward half-plane to [0, pi].
        cylinder_cell: cell size ``rho`` (m), ``phi`` (rad), ``z`` (m); one rho cell spanning the
            whole range makes a cylinder pillar a column along range.
        bev_cell_m: BEV cell size ``x y z`` in metres; the BEV range is ``data.point_range_m``.
    """

    cylinder_range: Tuple[float, float, float, float, float, float]
    cylinder_cell: Tuple[float, float, float]
    bev_cell_m: Tuple[float, float, float] = (0.16, 0.16, 5.0)

    def __post_init__(self) -> None:
        _check_range("cylinder_range", self.cylinder_range, ("rho", "phi", "z"))
        if self.cylinder_range[0] < 0:
            raise FieldError("cylinder_range", f"rho_min must be >= 0, got {self.cylinder_range[0]}")
        for key in ("cylinder_cell", "bev_cell_m"):
            if any(c <= 0 for c in getattr(self, key)):
                raise FieldError(key, f"cell sizes must be positive, got {list(getattr(self, key))}")


@dataclass(frozen=True)
class ModelConfig:
    """The detector: which MVFAN parts are on (Tables 4 and 5), sizes, anchors, losses, decoding.

    Per-class lists (``anchor_sizes_m``, ``anchor_z_m``, ``matched_iou``, ``unmatched_iou``) follow
    the order of ``data.classes``. See docs/design.md for what each switch does.

    Attributes:
        multi_view: MV: BEV and cylinder pillar views with ResNet feature extractors.
        positional_map: the Positional Map with its auxiliary loss L_ax (needs ``multi_view``).
        radar_assisted: FA: the Radar Feature Assisted point backbone and the radar maps.
        max_points_per_pillar: cap on the points that shape a pillar's PFN feature.
        pfn_channels: output width of the pillar feature nets.
        view_channels: width of each view's ResNet and of its point features.
        view_strides: strides of the view ResNet stages (one BasicBlock each).
        knn_k: neighbours of the kNN centres (Positional Map and radar blocks).
        pm_channels: width d of the positional encoding.
        fa_blocks: radar assisted blocks (each doubles the width and halves the points).
        fa_sample_ratio: share of points farthest point sampling keeps after each block.
        backbone_layer_nums, backbone_layer_strides, backbone_filters, backbone_upsample_strides,
        backbone_upsample_filters: the PointPillars 2D backbone.
        anchor_sizes_m: per class ``(l, w, h)`` of the anchors.
        anchor_z_m: per class z of the anchors' geometric centre (radar frame).
        anchor_rotations: anchor yaws (radians).
        matched_iou, unmatched_iou: per class BEV IoU above which an anchor is positive and
            below which it is background.
        weight_cls, weight_ax, weight_loc, weight_dir, weight_dir_cls: loss weights (Eq. loss_total).
        yaw_in_loc: the yaw's sine residual as the 7th term of L_loc (weight_loc), as in SECOND and
            OpenPCDet, instead of a separate L_dir weighted weight_dir (the paper's Eq. loss_total read
            literally; weight_dir is then unused). docs/results.md measures both.
        loss_normalize: ``"batch"``: every term divided by the positive anchors of the whole batch;
            ``"frame"``: each frame's terms by its own positives, then averaged over the frames (OpenPCDet).
        pfn_norm: BatchNorm statistics of the pillar feature nets over the kept ``"points"``, or over
            every ``"slots"`` of the padded pillars x max_points tensor, empty slots included (OpenPCDet).
        pfn_z_centre: decorate BEV points with ``z - centre_z`` as well as x and y (OpenPCDet's PillarVFE).
        attention_logits: the logits of every attention map (the Positional Map and each radar assisted
            block): ``"dot"``, ``q.k / sqrt(d)`` as the paper writes it (unbounded), or ``"cosine"``,
            q and k L2-normalised times a learnable temperature bounded to [0.1, 10] (mvfan.model.attention).
        pm_residual: the Positional Map's output ``F + gamma * (w @ F)`` with a learnable gamma starting
            at 0, instead of the paper's ``M_0 = w @ F``.
        score_threshold, nms_iou_threshold, nms_pre_max, max_detections: decoding.
    """

    multi_view: bool
    positional_map: bool
    radar_assisted: bool
    anchor_sizes_m: Tuple[Tuple[float, float, float], ...]
    anchor_z_m: Tuple[float, ...]
    matched_iou: Tuple[float, ...]
    unmatched_iou: Tuple[float, ...]
    anchor_rotations: Tuple[float, ...] = (0.0, 1.5707963267948966)
    max_points_per_pillar: int = 10
    pfn_channels: int = 64
    view_channels: int = 64
    view_strides: Tuple[int, ...] = (1, 2, 4)
    knn_k: int = 16
    pm_channels: int = 64
    fa_blocks: int = 3
    fa_sample_ratio: float = 0.5
    backbone_layer_nums: Tuple[int, ...] = (3, 5, 5)
    backbone_layer_strides: Tuple[int, ...] = (2, 2, 2)
    backbone_filters: Tuple[int, ...] = (64, 128, 256)
    backbone_upsample_strides: Tuple[int, ...] = (1, 2, 4)
    backbone_upsample_filters: Tuple[int, ...] = (128, 128, 128)
    weight_cls: float = 1.0
    weight_ax: float = 1.0
    weight_loc: float = 2.0
    weight_dir: float = 0.2
    weight_dir_cls: float = 0.2
    yaw_in_loc: bool = False
    loss_normalize: Literal["batch", "frame"] = "batch"
    pfn_norm: Literal["points", "slots"] = "points"
    pfn_z_centre: bool = False
    attention_logits: Literal["dot", "cosine"] = "dot"
    pm_residual: bool = False
    score_threshold: float = 0.1
    nms_iou_threshold: float = 0.01
    nms_pre_max: int = 1000
    max_detections: int = 500

    def __post_init__(self) -> None:
        if self.positional_map and not self.multi_view:
            raise FieldError("positional_map", "needs multi_view: the map combines the two views' point features")
        for key in ("max_points_per_pillar", "pfn_channels", "view_channels", "knn_k", "pm_channels", "nms_pre_max", "max_detections"):
            if getattr(self, key) < 1:
                raise FieldError(key, f"must be >= 1, got {getattr(self, key)}")
        if self.fa_blocks < 1:
            raise FieldError("fa_blocks", f"must be >= 1, got {self.fa_blocks}")
        if not 0.0 < self.fa_sample_ratio <= 1.0:
            raise FieldError("fa_sample_ratio", f"must be in (0, 1], got {self.fa_sample_ratio}")
        lengths = {len(getattr(self, k)) for k in ("backbone_layer_nums", "backbone_layer_strides", "backbone_filters",
                                                    "backbone_upsample_strides", "backbone_upsample_filters")}
        if len(lengths) != 1:
            raise FieldError("backbone_layer_nums", "the five backbone_* lists must have the same length")
        for i, size in enumerate(self.anchor_sizes_m):
            if any(v <= 0 for v in size):
                raise FieldError(f"anchor_sizes_m[{i}]", f"sizes must be positive, got {list(size)}")
        for i, (hi, lo) in enumerate(zip(self.matched_iou, self.unmatched_iou)):
            if not 0.0 <= lo <= hi <= 1.0:
                raise FieldError(f"matched_iou[{i}]", f"needs 0 <= unmatched_iou <= matched_iou <= 1, got {lo} and {hi}")
        if not 0.0 <= self.nms_iou_threshold <= 1.0:
            raise FieldError("nms_iou_threshold", f"must be in [0, 1], got {self.nms_iou_threshold}")


@dataclass(frozen=True)
class TrainConfig:
    """The training recipe (DESIGN.md sec. 7) and how a run is driven.

    Attributes:
        epochs: passes over the training split.
        max_steps: stop after this many optimizer steps (0: no cap); the one-cycle schedule spans
            ``min(epochs * steps_per_epoch, max_steps)`` steps, so a short run still anneals.
        batch_size: frames per optimizer step, over all processes together.
        micro_batch_size: frames per forward / backward pass of one process; gradients of the
            micro-batches are averaged (gradient accumulation). 0: the whole per-process batch.
        optimizer: ``"adamw"``: AdamW with betas ``(momentum_range[1], 0.999)``, torch's defaults;
            ``"adam_onecycle"``: OpenPCDet's ``adam_onecycle`` (Adam with decoupled weight decay on
            every parameter, the same update as AdamW, with beta2 0.99). Both cycle beta1 over
            ``momentum_range`` against the learning rate.
        lr: peak learning rate of the one-cycle schedule.
        weight_decay: the optimizer's decoupled weight decay.
        grad_clip_norm: clip the global gradient norm to this (0: no clipping).
        pct_start, div_factor, final_div_factor: the one-cycle shape: warm-up share, initial
            ``lr / div_factor``, final ``lr / div_factor / final_div_factor``.
        momentum_range: ``(base, max)`` of AdamW's beta1, cycled against the learning rate.
        precision: ``auto`` (bf16 where the device computes it natively: a CPU with AMX or
            AVX512-BF16, a GPU with bf16; fp32 elsewhere), ``fp32``, ``bf16`` (autocast, on CPU and
            CUDA) or ``fp16`` (CUDA AMP with a gradient scaler).
        kernels: layout and convolution kernels of the 2D networks (mvfan.engine.kernels):
            ``auto`` (measured once per machine and cached), ``native`` (channels_last, torch's
            kernels), ``gemm`` (channels_last, GEMM weight gradients), ``contiguous``.
        num_workers: DataLoader worker processes per training process.
        seed: seeds the weights, the frame order and the augmentations.
        eval_every_epochs: validate every this many epochs (0: only at the end); the run
            always validates after its last step.
        checkpoint_every_steps: also write the resumable checkpoint every this many steps
            (0: at epoch ends only).
        log_every_steps: write a training record (losses, lr) every this many steps.
        precise_bn_batches: before each validation, recompute the BatchNorm statistics over
            this many training micro-batches (0: keep the running statistics).
        best_metric: validation figure that picks the best checkpoint, a path into the
            evaluation JSON (``entire_area.mAP.3d.r11``); empty: the dataset's headline.
        eval_protocol: the protocol validation scores with (docs/evaluation.md): empty for the
            dataset's default (``vod``, ``astyx``), or ``vod-devkit-1.0.3`` / ``astyx-rpfa``.
        skip_bad_frames: the start-up check of the splits found frames that cannot be used
            (listed twice, files missing, files unreadable): train and validate on the others
            instead of stopping with the list (frames without points or labels always take part).
        max_nonfinite_steps: stop the run (checkpoint saved) after this many optimizer steps in a
            row skipped for a non-finite loss or gradient (0: never stop).
        diagnostics_frames: training frames (the first of the split, not augmented) on which every
            ``log_every_steps`` the attention maps are measured (mvfan.engine.diagnostics); 0: no
            attention probe (the gradient and update sizes per part are recorded all the same).
    """

    epochs: int = 80
    max_steps: int = 0
    batch_size: int = 8
    micro_batch_size: int = 0
    optimizer: Literal["adamw", "adam_onecycle"] = "adamw"
    lr: float = 0.003
    weight_decay: float = 0.01
    grad_clip_norm: float = 10.0
    pct_start: float = 0.4
    div_factor: float = 10.0
    final_div_factor: float = 1e4
    momentum_range: Tuple[float, float] = (0.85, 0.95)
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    kernels: Literal["auto", "native", "gemm", "contiguous"] = "auto"
    num_workers: int = 2
    seed: int = 0
    eval_every_epochs: int = 5
    checkpoint_every_steps: int = 200
    log_every_steps: int = 10
    precise_bn_batches: int = 16
    best_metric: str = ""
    eval_protocol: str = ""
    skip_bad_frames: bool = False
    max_nonfinite_steps: int = 20
    diagnostics_frames: int = 2

    def __post_init__(self) -> None:
        for key in ("epochs", "batch_size", "log_every_steps"):
            if getattr(self, key) < 1:
                raise FieldError(key, f"must be >= 1, got {getattr(self, key)}")
        for key in ("max_steps", "micro_batch_size", "num_workers", "eval_every_epochs", "checkpoint_every_steps",
                    "precise_bn_batches", "grad_clip_norm", "weight_decay", "max_nonfinite_steps", "diagnostics_frames"):
            if getattr(self, key) < 0:
                raise FieldError(key, f"must be >= 0, got {getattr(self, key)}")
        if self.micro_batch_size > self.batch_size:
            raise FieldError("micro_batch_size", f"must not exceed batch_size {self.batch_size}, got {self.micro_batch_size}")
        if not self.lr > 0:
            raise FieldError("lr", f"must be positive, got {self.lr}")
        if not 0.0 < self.pct_start < 1.0:
            raise FieldError("pct_start", f"must be in (0, 1), got {self.pct_start}")
        for key in ("div_factor", "final_div_factor"):
            if not getattr(self, key) >= 1.0:
                raise FieldError(key, f"must be >= 1, got {getattr(self, key)}")
        lo, hi = self.momentum_range
        if not 0.0 <= lo <= hi < 1.0:
            raise FieldError("momentum_range", f"needs 0 <= base <= max < 1, got {list(self.momentum_range)}")


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration: one section per stage, plus derived values."""

    data: DataConfig
    grid: GridConfig
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    model: Optional[ModelConfig] = None
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        if self.model is not None:
            n = len(self.data.classes)
            for key in ("anchor_sizes_m", "anchor_z_m", "matched_iou", "unmatched_iou"):
                if len(getattr(self.model, key)) != n:
                    raise FieldError(f"model.{key}", f"needs one entry per class of data.classes {list(self.data.classes)}, got {len(getattr(self.model, key))}")
        if self.augment.gt_sampling:
            missing = [c for c in self.augment.gt_sampling_classes if c not in self.data.classes]
            if missing:
                raise FieldError("augment.gt_sampling_classes", f"{missing} not in data.classes {list(self.data.classes)}")
        if self.train.eval_protocol:
            try:
                resolve_protocol(self.data.dataset, self.train.eval_protocol)
            except MvfanError as exc:
                raise FieldError("train.eval_protocol", str(exc)) from None
        # Build both grids now so that a range that is not a whole number of cells fails at load.
        for key, grid in (("grid.bev_cell_m", "bev_grid"), ("grid.cylinder_cell", "cylinder_grid")):
            try:
                getattr(self, grid)
            except ValueError as exc:
                raise FieldError(key, str(exc)) from None
            except OverflowError:  # (upper - lower) / cell is infinite: 1e308 ranges or 1e-300 cells
                raise FieldError(key, "range / cell size gives more cells than a float can count") from None

    @property
    def bev_grid(self) -> GridSpec:
        """BEV grid over ``data.point_range_m`` with cells ``grid.bev_cell_m`` (axes x, y, z)."""
        r = self.data.point_range_m
        return GridSpec(lower=r[:3], upper=r[3:], cell_size=self.grid.bev_cell_m, axis_names=("x", "y", "z"))

    @property
    def cylinder_grid(self) -> GridSpec:
        """Cylinder grid over ``grid.cylinder_range`` with cells ``grid.cylinder_cell`` (rho, phi, z)."""
        r = self.grid.cylinder_range
        return GridSpec(lower=r[:3], upper=r[3:], cell_size=self.grid.cylinder_cell, axis_names=("rho", "phi", "z"))

    @property
    def num_point_features(self) -> int:
        """Number of point columns C."""
        return len(self.data.point_features)

    @property
    def num_radar_features(self) -> int:
        """Number of radar-assisted features |R|."""
        return len(self.data.radar_features)


def _one_of(values: Sequence[int]) -> str:
    """``1, 3 or 5``; ``1`` for one value."""
    values = [str(v) for v in values]
    return values[0] if len(values) == 1 else ", ".join(values[:-1]) + " or " + values[-1]


def _check_unique(key: str, names: Sequence[str]) -> None:
    duplicates = sorted({n for n in names if list(names).count(n) > 1})
    if duplicates:
        raise FieldError(key, f"duplicate names {duplicates}")


def _check_range(key: str, values: Sequence[float], axes: Sequence[str]) -> None:
    n = len(axes)
    for axis, lo, hi in zip(axes, values[:n], values[n:]):
        if not hi > lo:
            raise FieldError(key, f"{axis}_max must exceed {axis}_min, got [{lo}, {hi}]")
