"""Provenance of a measured result: which code, model, data, software and machine made it.

:func:`provenance` gathers, in one dict that goes into benchmark JSON (one per table row in
``online3d benchmark``; one per file in ``benchmarks/bench_*.py``):

- ``git``: commit of the online3d source tree and whether tracked files were modified
  (``null`` when the code does not run from a git checkout or git is missing);
- ``runs``: per run folder, its full ``config.json`` content and the SHA-256 of each of its
  weights files (``*.safetensors``);
- ``data``: the data folder and its seeds, from the SynthRooms ``manifest.json`` of the
  folder and the per-scene ``<scene>/<scene>_manifest.json`` (``null`` seeds for other data);
- ``software``: python, torch (+ its CUDA), spconv, numpy versions;
- ``machine``: ``os.cpu_count()``, torch's intra-op thread count, the OMP / MKL thread
  variables, the platform and the CUDA device, if any;
- ``command``: the command line; ``timestamp``: UTC, ISO 8601.

Nothing here raises for missing pieces: what cannot be found is recorded as ``null``.
"""

from __future__ import annotations

import datetime
import hashlib
import importlib.metadata
import json
import os
import platform
import re
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from online3d.allocator import allocator_tuned

PACKAGE_DIR = Path(__file__).resolve().parents[1]
"""The online3d package folder: its git checkout (if any) is the repository recorded."""

_CHUNK = 1 << 20


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _git(repo: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", *args],
            cwd=repo,
            capture_output=True,
            text=True,
            timeout=20,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_info(repo: str | Path | None = None) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None, "root": path or None}`` of the git
    checkout holding ``repo`` (default: the online3d package folder). ``dirty``: tracked files
    differ from the commit (untracked files do not count)."""
    where = Path(repo) if repo is not None else PACKAGE_DIR
    if not where.is_dir():
        where = where.parent
    commit = _git(where, "rev-parse", "HEAD")
    if not commit:
        return {"commit": None, "dirty": None, "root": None}
    status = _git(where, "status", "--porcelain", "--untracked-files=no")
    root = _git(where, "rev-parse", "--show-toplevel")
    return {"commit": commit, "dirty": None if status is None else bool(status), "root": root}


def run_info(run: str | Path) -> dict[str, Any]:
    """Config and weights hashes of a run folder (or of the folder of a weights / config file).

    Returns:
        ``{"path", "config": the parsed config.json or None, "weights": {file name: sha256}}``.
    """
    p = Path(run)
    folder = p.parent if p.is_file() else p
    config: Any = None
    cfg_path = folder / "config.json"
    if cfg_path.is_file():
        try:
            config = json.loads(cfg_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            config = {"error": f"{cfg_path}: unreadable ({e})"}
    weights = {}
    if folder.is_dir():
        for w in sorted(folder.glob("*.safetensors")):
            weights[w.name] = sha256_file(w)
    if p.is_file() and p.suffix == ".safetensors" and p.name not in weights:
        weights[p.name] = sha256_file(p)
    return {"path": str(run), "config": config, "weights": weights}


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return obj if isinstance(obj, dict) else None


def data_info(data_dir: str | Path | None) -> dict[str, Any]:
    """Seeds of a data folder (SynthRooms manifests) and its path.

    Returns:
        ``{"path", "generator", "seed" (of the folder's manifest.json), "config" (the
        generator's settings), "scenes": {scene: {"seed", "index"}} (per-scene manifests)}``;
        fields without a manifest are ``None`` / empty.
    """
    out: dict[str, Any] = {"path": None, "generator": None, "seed": None, "config": None,
                           "scenes": {}}  # fmt: skip
    if data_dir is None:
        return out
    root = Path(data_dir)
    out["path"] = str(data_dir)
    top = _read_json(root / "manifest.json")
    if top is not None:
        out["generator"] = top.get("generator")
        out["seed"] = top.get("seed")
        out["config"] = top.get("config")
    if root.is_dir():
        for scene in sorted(p for p in root.iterdir() if p.is_dir()):
            m = _read_json(scene / f"{scene.name}_manifest.json")
            if m is not None and "seed" in m:
                out["scenes"][scene.name] = {"seed": m.get("seed"), "index": m.get("index")}
    return out


def _version(name: str) -> str | None:
    """Version of an installed package: the imported module's ``__version__``, else the
    installed distribution ``name`` or, for spconv, ``spconv-cuNNN`` (a CUDA build), without
    importing it."""
    mod = sys.modules.get(name.replace("-", "_"))
    if mod is not None and getattr(mod, "__version__", None) is not None:
        return str(mod.__version__)
    for dist in importlib.metadata.distributions():
        dist_name = (dist.metadata["Name"] or "").lower().replace("_", "-")
        if dist_name == name or (name == "spconv" and re.fullmatch(r"spconv-cu\d+", dist_name)):
            return dist.version
    return None


def software_info() -> dict[str, Any]:
    """Versions of python, torch (and the CUDA it was built with), spconv, spconv-triton and
    numpy, and the sparse backend in use (when :mod:`online3d.sparse` is imported)."""
    info: dict[str, Any] = {"python": platform.python_version()}
    for name in ("torch", "spconv", "numpy"):
        info[name] = _version(name)
    torch = sys.modules.get("torch")
    info["torch_cuda"] = getattr(getattr(torch, "version", None), "cuda", None)
    triton = _version("spconv-triton")
    if triton is not None:
        info["spconv_triton"] = triton
    conv = sys.modules.get("online3d.sparse.conv")
    if conv is not None:
        info["sparse_backend"] = conv.BACKEND
    return info


def machine_info() -> dict[str, Any]:
    """CPU count, torch's thread count (as set now), thread variables, whether the C allocator
    keeps freed memory (:mod:`online3d.allocator`), platform, GPU."""
    info: dict[str, Any] = {
        "cpu_count": os.cpu_count(),
        "torch_threads": None,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "mkl_num_threads": os.environ.get("MKL_NUM_THREADS"),
        "allocator_tuned": allocator_tuned(),
        "platform": platform.platform(),
        "cuda_device": None,
    }
    torch = sys.modules.get("torch")  # the measuring code imported it, if it uses torch
    if torch is not None:
        info["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["cuda_device"] = torch.cuda.get_device_name()
    return info


def provenance(
    run_dirs: Sequence[str | Path],
    data_dir: str | Path | None,
    command: Sequence[str] | None = None,
    data_seeds: dict[str, Any] | None = None,
    repo: str | Path | None = None,
) -> dict[str, Any]:
    """Everything needed to say where a measurement came from (see the module doc).

    Args:
        run_dirs: run folders (or their weights files) whose models were measured; an empty
            list for untrained models.
        data_dir: the data folder read, or None (data generated in memory).
        command: the command line (default ``sys.argv``).
        data_seeds: seeds of data generated in memory (e.g. ``{"seed": 3, "index": 0}``);
            merged into ``data``.
        repo: folder inside the git checkout to record (default: the online3d package).

    Returns:
        ``{"git", "runs": {run: run_info}, "data", "software", "machine", "command",
        "timestamp"}``, JSON-serialisable.
    """
    data = data_info(data_dir)
    if data_seeds:
        data.update(data_seeds)
    return {
        "git": git_info(repo),
        "runs": {str(r): run_info(r) for r in run_dirs},
        "data": data,
        "software": software_info(),
        "machine": machine_info(),
        "command": list(sys.argv if command is None else command),
        "timestamp": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
