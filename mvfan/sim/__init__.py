"""Radar scene simulator that writes View-of-Delft- and Astyx-format datasets.

The model (scene, sensor, Doppler, clutter, multi-scan accumulation) and all its constants are
documented in docs/simulator.md.
"""

from mvfan.sim.dataset import SimulationSummary, write_dataset
from mvfan.sim.frame import SimFrame, simulate_frame

__all__ = ["SimFrame", "SimulationSummary", "simulate_frame", "write_dataset"]
