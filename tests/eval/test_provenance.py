"""provenance(): git commit, run configs and weights hashes, data seeds, versions, machine."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from online3d.data.synth.generate import SynthConfig, generate_dataset
from online3d.eval.provenance import PACKAGE_DIR, provenance, sha256_file

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _head(where: Path) -> str | None:
    out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True,
                         check=False)  # fmt: skip
    return out.stdout.strip() if out.returncode == 0 else None


@needs_git
def test_commit_matches_git_rev_parse_head_inside_the_repo():
    head = _head(PACKAGE_DIR)
    if head is None:
        pytest.skip("online3d does not run from a git checkout here")
    git = provenance([], None)["git"]
    assert git["commit"] == head
    assert isinstance(git["dirty"], bool)
    cmd = ["git", "status", "--porcelain", "--untracked-files=no"]
    dirty = subprocess.run(cmd, cwd=PACKAGE_DIR, capture_output=True, text=True, check=False)
    assert git["dirty"] == bool(dirty.stdout.strip())


def test_outside_a_git_repo_records_null(tmp_path, monkeypatch):
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path.parent))
    git = provenance([], None, repo=tmp_path)["git"]
    assert git == {"commit": None, "dirty": None, "root": None}
    monkeypatch.setenv("PATH", str(tmp_path))  # no git program at all
    assert provenance([], None, repo=tmp_path)["git"]["commit"] is None


def test_run_config_and_weights_sha256(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    blob = os.urandom(3 * (1 << 20) + 17)  # more than one read chunk
    (run / "model.safetensors").write_bytes(blob)
    (run / "extra.safetensors").write_bytes(b"abc")
    (run / "config.json").write_text(json.dumps({"name": "r", "train": {"seed": 4}}))
    info = provenance([run, tmp_path / "missing"], None)["runs"]
    assert info[str(run)]["config"] == {"name": "r", "train": {"seed": 4}}
    assert info[str(run)]["weights"] == {
        "extra.safetensors": hashlib.sha256(b"abc").hexdigest(),
        "model.safetensors": hashlib.sha256(blob).hexdigest(),
    }
    assert sha256_file(run / "model.safetensors") == hashlib.sha256(blob).hexdigest()
    # a weights file given instead of its folder is the same run
    by_file = provenance([run / "model.safetensors"], None)["runs"]
    assert by_file[str(run / "model.safetensors")]["config"]["name"] == "r"
    assert info[str(tmp_path / "missing")] == {
        "path": str(tmp_path / "missing"), "config": None, "weights": {},
    }  # fmt: skip


def test_data_seeds_from_the_synthrooms_manifests(tmp_path):
    generate_dataset(tmp_path / "d", 2, seed=7, config=SynthConfig(frames=2, width=32, height=24),
                     progress=False)  # fmt: skip
    data = provenance([], tmp_path / "d")["data"]
    assert data["generator"] == "synthrooms" and data["seed"] == 7
    assert data["config"]["width"] == 32
    assert data["scenes"] == {"synth_s7_0000": {"seed": 7, "index": 0},
                              "synth_s7_0001": {"seed": 7, "index": 1}}  # fmt: skip
    other = provenance([], tmp_path, data_seeds={"seed": 3})["data"]  # no manifest there
    assert other["generator"] is None and other["seed"] == 3 and other["path"] == str(tmp_path)


def test_versions_machine_command_and_json(tmp_path):
    torch.set_num_threads(1)
    p = provenance([], None, command=["online3d", "benchmark", "--points", "5"])
    assert p["software"]["torch"] == torch.__version__
    assert p["software"]["spconv"]  # installed with the project
    assert p["machine"]["cpu_count"] == os.cpu_count()
    assert p["machine"]["torch_threads"] == torch.get_num_threads() == 1
    assert p["command"] == ["online3d", "benchmark", "--points", "5"]
    assert p["timestamp"].endswith("+00:00")
    assert json.loads(json.dumps(p)) == p
