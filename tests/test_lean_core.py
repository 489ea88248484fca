"""The core (perceiver, training, evaluation, the sparse backend) with the optional libraries
made unimportable: it imports, streams the real fixture, and the optional features say what
to install (online3d.optional)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import importlib, importlib.abc, sys
    BLOCKED = {"rerun", "plyfile", "matplotlib", "pyrealsense2", "kiss_icp", "libusb_package"}

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, Block())
    for name in ("online3d.perceiver", "online3d.train.loop", "online3d.train.command",
                 "online3d.eval.benchmark", "online3d.eval.detection_benchmark",
                 "online3d.eval.instance_benchmark", "online3d.data.readers",
                 "online3d.data.synth", "online3d.cli", "online3d.sparse"):
        importlib.import_module(name)

    import torch
    torch.set_num_threads(1)
    from online3d.data.readers import open_sequence
    from online3d.perceiver import OnlinePerceiver

    perceiver = OnlinePerceiver.from_pretrained("semantic", num_points=1500)
    for k, frame in enumerate(open_sequence(sys.argv[1])):
        scene = perceiver.step(frame)
        if k == 1:
            break
    assert len(scene.points) > 0 and len(scene.labels) == len(scene.points)

    from online3d.viz.plots import plot_benchmark
    try:
        plot_benchmark({"columns": ["1 seq"], "rows": {"a": [1.0]}}, "x.png")
    except ImportError as e:
        assert "pip install matplotlib" in str(e), e
    else:
        raise AssertionError("plot_benchmark ran without matplotlib")
    from online3d.optional import require
    try:
        require("plyfile", "reading ScanNet meshes")
    except ImportError as e:
        assert "reading ScanNet meshes needs plyfile" in str(e) and "pip install plyfile" in str(e)
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    assert not loaded, loaded
    print("lean core ok")
    """
)


def test_core_runs_without_the_optional_libraries(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    fixture = ROOT / "tests/fixtures/slambook_dining"
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(fixture)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]
    assert run.stdout.strip().endswith("lean core ok")
