"""What the tests share that is no test: helpers (``engine_helpers``: the tiny model, running `mvfan`),
reference implementations to check the package against (``official_kitti_statistics``,
``official_rotate_iou``: the official KITTI evaluation's code paths; ``pillars``: gathering a canvas
at the pillars), the worker scripts of the multi-process tests and the resolved-config regenerator.

The test files import them as ``support.<module>`` (pytest puts ``tests/`` on ``sys.path``); the
worker scripts, run as ``python tests/support/<worker>.py``, import their neighbours directly.
"""
