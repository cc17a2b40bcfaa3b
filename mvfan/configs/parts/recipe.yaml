# The training recipe that every model config starts from (demo.yaml shortens it).
# A part of the built-in configs, not a config by itself; docs/config.md.

train:
  # The paper's recipe (Sec. 4.3): AdamW, one-cycle schedule, 80 epochs, batch 8, gradient clip 10.
  epochs: 80
  # Stop after this many optimizer steps (0: no cap); the schedule then spans the capped run.
  max_steps: 0
  # Frames per optimizer step over all processes; micro_batch_size > 0 accumulates gradients
  # over micro-batches of that many frames (0: the whole per-process batch at once).
  batch_size: 8
  micro_batch_size: 0
  # adamw (beta2 0.999) or adam_onecycle (OpenPCDet's: the same decoupled weight decay, beta2 0.99).
  optimizer: adamw
  # Peak learning rate, AdamW weight decay, global gradient-norm clip (0: none).
  lr: 0.003
  weight_decay: 0.01
  grad_clip_norm: 10.0
  # One-cycle shape: warm-up share, start at lr / div_factor, end at lr / div_factor / final_div_factor;
  # beta1 cycles between momentum_range (base, max) against the learning rate.
  pct_start: 0.4
  div_factor: 10.0
  final_div_factor: 10000.0
  momentum_range: [0.85, 0.95]
  # auto: bf16 where the device computes it natively (CPUs with AMX or AVX512-BF16, GPUs with bf16),
  # fp32 elsewhere (bf16 is emulated, and several times slower, on other CPUs); or fp32, bf16
  # (autocast), fp16 (CUDA AMP).
  precision: auto
  # Layout and convolution kernels of the 2D networks: auto (measured once per machine, cached),
  # native (channels_last, torch's kernels), gemm (channels_last, GEMM weight gradients), contiguous.
  kernels: auto
  # DataLoader workers per process; seed of weights, frame order and augmentations.
  num_workers: 2
  seed: 0
  # Validate every N epochs (0: only at the end; the run always validates after its last step).
  eval_every_epochs: 5
  # Resumable checkpoint every N steps as well as at epoch ends (0: epoch ends only).
  checkpoint_every_steps: 200
  # Training record (losses, lr) every N steps.
  log_every_steps: 10
  # Recompute BatchNorm statistics over N training micro-batches before each validation (0: off).
  precise_bn_batches: 16
  # Validation figure that picks checkpoints/best.pt; empty: the dataset's headline
  # (VoD entire_area.mAP.3d.r11, Astyx moderate.Car.3d.r11).
  best_metric: ""
  # Protocol validation scores with (docs/evaluation.md); empty: the dataset's default (vod, astyx),
  # or vod-devkit-1.0.3 (the vod-tudelft 1.0.3 package's offsets) / astyx-rpfa (the RPFA-Net pipeline).
  eval_protocol: ""
  # Frames the start-up check finds unusable (listed twice, files missing or unreadable): false stops
  # with the list, true trains and validates on the other frames (mvfan train --skip-bad-frames).
  # Frames without points or labels are legitimate radar data and always take part.
  skip_bad_frames: false
  # Steps with a non-finite loss or gradient skip their update; stop (checkpoint saved) after this
  # many in a row (0: never stop).
  max_nonfinite_steps: 20
  # Training frames on which the attention maps are measured every log_every_steps (0: none); metrics.jsonl
  # records them with each part's gradient and update sizes (docs/training.md, "Diagnostics").
  diagnostics_frames: 2
