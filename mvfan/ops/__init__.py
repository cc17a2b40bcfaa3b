"""Pure-torch geometric ops: overlaps (rotated IoU), NMS, pillarization, scatter, kNN, sampling,
interpolation. No compiled extensions; everything runs on CPU and CUDA alike."""
