"""mvfan: 3D object detection on 4D radar point clouds."""

__version__ = "0.1.0"
