"""The datasets by name, and what a config or a command line is checked against without loading them.

In the config layer (imports nothing but errors.py; no numpy, no torch): the command line builds its
options (``--dataset``, ``--protocol``) and the config checks ``data.dataset``, ``data.num_scans`` and
``train.eval_protocol`` from here. Everything else about a dataset (loader, detection files, ground
truth, protocols) lives in its home, ``mvfan/datasets/<name>/``, and its entry of
:data:`mvfan.datasets.DATASETS`, whose keys are the names here (docs/layout.md).
"""

from __future__ import annotations

from typing import Optional

from mvfan.errors import MvfanError

__all__ = ["NUM_SCANS", "PROTOCOLS", "TITLES", "resolve_protocol"]

# The protocols of each dataset, the default first (docs/evaluation.md):
# * vod: the VoD devkit's evaluation as maintained (its main branch; equal to OpenPCDet's KITTI evaluator);
# * vod-devkit-1.0.3: as the vod-tudelft 1.0.3 package ships it, with +0.01 rad / +0.01 px on every detection;
# * astyx: Car at IoU 0.5 on the correct radar-frame boxes;
# * astyx-rpfa: the RPFA-Net pipeline behind the published Astyx numbers, its geometry errors included.
PROTOCOLS = {"vod": ("vod", "vod-devkit-1.0.3"), "astyx": ("astyx", "astyx-rpfa")}
# How messages name each dataset.
TITLES = {"vod": "VoD", "astyx": "Astyx"}
# The numbers of accumulated radar scans each dataset is released with (VoD: radar, radar_3frames, radar_5frames).
NUM_SCANS = {"vod": (1, 3, 5), "astyx": (1,)}


def resolve_protocol(dataset: str, protocol: Optional[str] = None) -> str:
    """The protocol name to use on ``dataset``: ``protocol`` checked against the dataset's, or its default."""
    if dataset not in PROTOCOLS:
        raise MvfanError(f"unknown dataset {dataset!r}; expected {' or '.join(PROTOCOLS)}")
    names = PROTOCOLS[dataset]
    if protocol is None or protocol == "":
        return names[0]
    if protocol not in names:
        other = [d for d, ns in PROTOCOLS.items() if protocol in ns]
        hint = f" (it is a protocol of {other[0]})" if other else ""
        raise MvfanError(f"protocol {protocol!r} does not apply to {dataset}{hint}; {dataset} protocols: {', '.join(names)}")
    return protocol
