"""Atomic writes: the destination holds the old or the new content, never a partial one; no
temporary file is left behind; the helpers are used by plots, recordings and .sens files."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

from online3d.fileio import (
    atomic_open,
    atomic_path,
    atomic_save,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)


def names(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_writes_create_parents_and_replace(tmp_path):
    p = tmp_path / "a" / "b" / "x.json"
    atomic_write_json(p, {"k": [1, 2]}, indent=None)
    assert p.read_text() == '{"k": [1, 2]}\n'
    atomic_write_text(p, "héllo")
    assert p.read_text(encoding="utf-8") == "héllo"
    atomic_write_bytes(p, b"\x00\x01")
    assert p.read_bytes() == b"\x00\x01"
    assert names(p.parent) == ["x.json"]


def test_failure_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    p = tmp_path / "x.bin"
    atomic_write_bytes(p, b"old")

    with pytest.raises(KeyboardInterrupt), atomic_open(p) as f:
        f.write(b"partial")
        raise KeyboardInterrupt
    assert p.read_bytes() == b"old" and names(tmp_path) == ["x.bin"]

    def writer(tmp):
        tmp.write_bytes(b"partial")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_save(p, writer)
    assert p.read_bytes() == b"old" and names(tmp_path) == ["x.bin"]
    # not JSON: refused before anything is written
    with pytest.raises(TypeError):
        atomic_write_json(p, {"x": object()})
    assert p.read_bytes() == b"old" and names(tmp_path) == ["x.bin"]


def test_atomic_save_gives_a_sibling_path_with_the_suffix(tmp_path):
    p = tmp_path / "fig.png"
    seen = []

    def writer(tmp):
        seen.append(tmp)
        assert tmp.parent == tmp_path and tmp.suffix == ".png" and tmp.name.startswith(".")
        assert not p.exists()  # the destination appears only when the writer is done
        tmp.write_bytes(b"png")

    assert atomic_save(p, writer) == p
    assert p.read_bytes() == b"png" and not seen[0].exists()
    with pytest.raises(FileNotFoundError, match="left no file"), atomic_path(p) as tmp:
        tmp.unlink()
    assert p.read_bytes() == b"png"


def test_permissions_follow_umask_or_the_replaced_file(tmp_path):
    old = os.umask(0o022)
    try:
        p = tmp_path / "new.txt"
        atomic_write_text(p, "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644  # as open(..., "w"), not mkstemp's 600
        os.chmod(p, 0o640)
        atomic_write_text(p, "y")
        assert stat.S_IMODE(p.stat().st_mode) == 0o640
    finally:
        os.umask(old)


def test_torch_and_safetensors_writers(tmp_path):
    import torch
    from safetensors.torch import load_file, save_file

    atomic_save(tmp_path / "w.safetensors", lambda t: save_file({"a": torch.ones(2)}, str(t)))
    assert torch.equal(load_file(str(tmp_path / "w.safetensors"))["a"], torch.ones(2))
    atomic_save(tmp_path / "s.pt", lambda t: torch.save({"b": torch.zeros(1)}, t))
    assert torch.load(tmp_path / "s.pt", weights_only=True)["b"].shape == (1,)
    assert names(tmp_path) == ["s.pt", "w.safetensors"]


def test_plot_is_written_atomically_even_without_suffix(tmp_path):
    pytest.importorskip("matplotlib")
    from online3d.viz.plots import plot_benchmark

    table = {"columns": ["a", "b"], "rows": {"m": [1.0, 2.0]}, "metric": "x"}
    out = plot_benchmark(table, tmp_path / "p.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plot_benchmark(table, tmp_path / "bare")  # PNG, as savefig would do
    assert (tmp_path / "bare").read_bytes()[:4] == b"\x89PNG"
    assert names(tmp_path) == ["bare", "p.png"]


def test_recording_appears_only_when_closed(tmp_path):
    pytest.importorskip("rerun")
    from online3d.viz.recording import StreamRecorder

    path = tmp_path / "s.rrd"
    path.write_bytes(b"previous")
    rec = StreamRecorder(path)
    rec.log_scene(0, np.zeros((4, 3)))
    rec.log_text(0, "hello")
    assert path.read_bytes() == b"previous"  # the stream goes to a temporary sibling
    rec.close()
    assert path.read_bytes()[:4] == b"RRF2"
    assert names(tmp_path) == ["s.rrd"]


def test_sens_writer_leaves_no_partial_file(tmp_path):
    from online3d.data.frame import Frame
    from online3d.data.readers import write_sens

    K = np.array([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    good = Frame(rgb=np.zeros((6, 8, 3), np.uint8), depth=np.ones((6, 8), np.float32), K=K,
                 T_wc=np.eye(4), index=0)  # fmt: skip
    bad = Frame(rgb=np.zeros((4, 8, 3), np.uint8), depth=np.ones((4, 8), np.float32), K=K,
                T_wc=np.eye(4), index=1)  # fmt: skip
    with pytest.raises(ValueError, match="a .sens holds one camera"):
        write_sens(tmp_path / "x.sens", [good, bad])
    assert names(tmp_path) == []
    assert write_sens(tmp_path / "x.sens", [good]) == 1
    assert names(tmp_path) == ["x.sens"]


def test_json_helper_matches_json_dumps(tmp_path):
    obj = {"a": 1.5, "b": [None, "x"]}
    atomic_write_json(tmp_path / "o.json", obj, indent=1)
    assert (tmp_path / "o.json").read_text() == json.dumps(obj, indent=1) + "\n"
