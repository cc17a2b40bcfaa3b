"""View-of-Delft's home: its loader (``loader.py``), KITTI detection files (``detection_files.py``),
protocols (``protocol.py``) and its entry of :data:`mvfan.datasets.DATASETS` with the ground truth
for evaluation (``entry.py``)."""
