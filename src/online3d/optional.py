"""The optional libraries, imported where they are used, with what to install when missing.

The core (the perceiver, training, evaluation; :mod:`online3d.sparse`'s backend) needs only
torch, numpy, scipy, pillow, safetensors and tqdm. These serve single features:

- ``plyfile``: reading ScanNet / SceneNN meshes, writing them from SynthRooms;
- ``matplotlib``: the benchmark plots;
- ``rerun`` (``rerun-sdk``): recordings and the live viewer;
- ``pyrealsense2`` and ``kiss_icp``: the camera extra (``online3d[camera]``).

``pip install online3d`` brings all but the camera extra; a lean install (for example a GPU
machine that brings its own torch: ``benchmarks/gpu_check.sh``) may lack them.
"""

from __future__ import annotations

import importlib
from types import ModuleType

INSTALL = {
    "plyfile": "pip install plyfile",
    "matplotlib": "pip install matplotlib",
    "rerun": "pip install rerun-sdk",
    "pyrealsense2": "pip install 'online3d[camera]'",
    "kiss_icp": "pip install 'online3d[camera]'",
}


def require(module: str, purpose: str) -> ModuleType:
    """Import ``module`` (e.g. ``"plyfile"``, ``"matplotlib.figure"``) for ``purpose``.

    Raises:
        ImportError: naming the purpose, the missing library and the command that installs it.
    """
    try:
        return importlib.import_module(module)
    except ImportError as e:
        top = module.split(".")[0]
        hint = INSTALL.get(top, f"pip install {top}")
        raise ImportError(f"{purpose} needs {top}, which is not importable ({e}): {hint}") from e
