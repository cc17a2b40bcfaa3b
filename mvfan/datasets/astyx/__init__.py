"""Astyx HiRes2019's home: its loader (``loader.py``), JSON detection files (``detection_files.py``),
protocols (``protocol.py``; ``rpfa.py``, the RPFA-Net pipeline behind the published numbers) and its
entry of :data:`mvfan.datasets.DATASETS` with the ground truth for evaluation (``entry.py``)."""
