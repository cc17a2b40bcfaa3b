"""Deployment: the learned network as an ONNX graph, run by ONNX Runtime or OpenVINO (docs/deploy.md).

* :mod:`mvfan.deploy.graph`: the network of one frame as a function of tensors (its inputs: the
  points and their plan of indices).
* :mod:`mvfan.deploy.export`: ``mvfan export --format onnx`` (the graph, with the resolved config
  and what pre- and post-processing need stored in the file).
* :mod:`mvfan.deploy.runtime`: :class:`~mvfan.deploy.runtime.ExportedModel`, an exported file
  behind the interface of a model (call it on a point batch, decode its output), so every
  inference command takes a file where it takes a checkpoint.

The runtimes are an extra: ``pip install 'mvfan[deploy]'``.
"""

from mvfan.errors import MvfanError

DEPLOY_EXTRA = "pip install 'mvfan[deploy]'"


def require(module: str):
    """Import ``module`` (onnx, onnxruntime, openvino, nncf) or say which extra installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MvfanError(f"{module} is not installed ({err}); install the deployment extra: {DEPLOY_EXTRA}") from None


__all__ = ["DEPLOY_EXTRA", "require"]
