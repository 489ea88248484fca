"""SynthRooms files: ScanNet layout, determinism, formats, the scene reader and the CLI."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from plyfile import PlyData

from online3d.cli import main as cli_main
from online3d.data.classes import SCANNET20_NYU40_IDS, read_scannet_label_map
from online3d.data.synth import SynthConfig, SynthScene, generate_dataset, load_synth_scene
from online3d.data.synth.writer import SynthFormatError

CFG = SynthConfig(frames=5, width=80, height=60, point_spacing=0.04)


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    out = tmp_path_factory.mktemp("a")
    paths = generate_dataset(out, 2, 0, CFG, preview=True, progress=False)
    return out, paths


def test_layout_of_the_output(run_a):
    out, paths = run_a
    assert [p.name for p in paths] == ["synth_s0_0000", "synth_s0_0001"]
    man = json.loads((out / "manifest.json").read_text())
    assert man["schema_version"] == 1 and man["generator"] == "synthrooms"
    assert (man["seed"], man["width"], man["height"], man["frames"]) == (0, 80, 60, 5)
    assert man["scenes"] == ["synth_s0_0000", "synth_s0_0001"]
    d = paths[0]
    for f in range(5):
        for sub, ext in (
            ("color", "jpg"),
            ("depth", "png"),
            ("pose", "txt"),
            ("label-filt", "png"),
            ("instance-filt", "png"),
        ):
            assert (d / sub / f"{f}.{ext}").is_file(), (sub, f)
    assert (d / "preview.png").is_file() and (d / "synth_s0_0000_scene.ply").is_file()
    K = np.loadtxt(d / "intrinsic" / "intrinsic_depth.txt")
    assert np.allclose(K, np.loadtxt(d / "intrinsic" / "intrinsic_color.txt"))
    assert np.allclose(K[:3, :3], [[72.5, 0, 39.5], [0, 72.5, 29.5], [0, 0, 1]])
    assert np.allclose(K[3], [0, 0, 0, 1]) and np.allclose(K[:3, 3], 0)


def test_label_map_tsv(run_a):
    out, _ = run_a
    with (out / "scannetv2-labels.combined.tsv").open(newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    assert {"id", "raw_category", "category", "nyu40id", "nyu40class"} <= set(rows[0])
    assert {int(r["id"]) for r in rows} == set(SCANNET20_NYU40_IDS) | {22}
    assert all(r["raw_category"] == r["category"] for r in rows)
    raw = read_scannet_label_map(out / "scannetv2-labels.combined.tsv")
    assert raw[22] == 22 and all(raw[i] == i for i in SCANNET20_NYU40_IDS)


def test_frame_files_match_rendered_frames(run_a):
    out, paths = run_a
    scene = SynthScene.sample(0, 0, CFG)
    frames = list(scene.frames())
    holes_labelled = 0
    for f, fr in enumerate(frames):
        depth = np.array(Image.open(paths[0] / "depth" / f"{f}.png"))
        assert depth.dtype == np.uint16 and depth.shape == (60, 80)
        assert np.abs(depth / 1000.0 - fr.depth).max() <= 0.0005 + 1e-6
        lab = np.array(Image.open(paths[0] / "label-filt" / f"{f}.png"))
        assert set(np.unique(lab)) <= set(SCANNET20_NYU40_IDS) | {0, 22}
        ins = np.array(Image.open(paths[0] / "instance-filt" / f"{f}.png")).astype(np.int32)
        assert np.array_equal(ins, fr.instance)
        holes_labelled += int(np.sum((depth == 0) & (lab > 0)))
        pose = np.loadtxt(paths[0] / "pose" / f"{f}.txt")
        assert pose.shape == (4, 4) and np.allclose(pose, fr.T_wc, atol=1e-7)
        rgb = np.array(Image.open(paths[0] / "color" / f"{f}.jpg"))
        assert rgb.shape == (60, 80, 3) and np.abs(rgb.astype(int) - fr.rgb).mean() < 6
    assert holes_labelled > 0  # labels are written where depth is missing


def test_scene_ply_and_manifest_round_trip(run_a):
    _, paths = run_a
    d = paths[1]
    ply = PlyData.read(str(d / "synth_s0_0001_scene.ply"))
    v = ply["vertex"]
    types = {p.name: p.val_dtype for p in v.properties}
    assert types == {
        "x": "f4",
        "y": "f4",
        "z": "f4",
        "red": "u1",
        "green": "u1",
        "blue": "u1",
        "label": "u2",
        "instance": "i4",
    }
    gt = load_synth_scene(d)
    ref = SynthScene.sample(0, 1, CFG).ground_truth()
    assert np.array_equal(gt.points, ref.points) and np.array_equal(gt.colors, ref.colors)
    assert np.array_equal(gt.semantic, ref.semantic) and np.array_equal(gt.instance, ref.instance)
    assert np.allclose(gt.boxes, ref.boxes, atol=1e-5)
    assert np.array_equal(gt.box_classes, ref.box_classes)
    assert np.array_equal(np.asarray(v["x"]), gt.points[:, 0])
    man = json.loads((d / "synth_s0_0001_manifest.json").read_text())
    assert man["scene"] == "synth_s0_0001" and man["index"] == 1 and man["seed"] == 0
    assert len(man["room_size"]) == 3 and man["frames"] == 5
    for o in man["objects"]:
        assert SCANNET20_NYU40_IDS[o["class18"] + 2] == o["nyu40"]
        assert set(
            np.unique(np.asarray(v["label"])[np.asarray(v["instance"]) == o["instance"]])
        ) == {o["nyu40"]}


def test_runs_are_byte_identical_and_scenes_independent(run_a, tmp_path):
    out_a, _ = run_a
    generate_dataset(tmp_path / "b", 2, 0, CFG, preview=True, progress=False)
    a, b = _files(out_a), _files(tmp_path / "b")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    generate_dataset(tmp_path / "c", 1, 0, CFG, preview=True, progress=False)
    c = _files(tmp_path / "c")
    for k, data in c.items():
        if k.startswith("synth_s0_0000"):
            assert a[k] == data, k
    generate_dataset(tmp_path / "d", 1, 1, CFG, progress=False)
    d = _files(tmp_path / "d")
    assert d["synth_s1_0000/synth_s1_0000_scene.ply"] != a["synth_s0_0000/synth_s0_0000_scene.ply"]
    assert d["synth_s1_0000/depth/0.png"] != a["synth_s0_0000/depth/0.png"]


def test_reader_errors_name_the_file(tmp_path):
    with pytest.raises(SynthFormatError, match="manifest not found"):
        load_synth_scene(tmp_path / "synth_s0_0000")
    d = tmp_path / "synth_s0_0000"
    d.mkdir()
    (d / "synth_s0_0000_manifest.json").write_text('{"schema_version": 1, "objects": []}')
    (d / "synth_s0_0000_scene.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
        b"end_header\n" + b"\0" * 8
    )
    with pytest.raises(SynthFormatError, match="truncated"):
        load_synth_scene(d)


def test_cli_writes_a_scene(tmp_path, capsys):
    rc = cli_main(
        [
            "synth",
            "--scenes",
            "1",
            "--frames",
            "2",
            "--width",
            "48",
            "--height",
            "36",
            "--out",
            str(tmp_path),
            "--quiet",
            "--preview",
            "--seed",
            "12",  # scene 0 of seed 12 is a (small, fast) bathroom
        ]
    )
    assert rc == 0
    assert str(tmp_path.resolve()) in capsys.readouterr().out
    assert (tmp_path / "synth_s12_0000" / "preview.png").is_file()
    assert json.loads((tmp_path / "manifest.json").read_text())["seed"] == 12
    assert cli_main(["synth", "--frames", "0", "--out", str(tmp_path), "--quiet"]) == 2
