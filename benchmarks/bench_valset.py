"""How much context a validation set needs: objects seen whole in one frame vs over the stream.

For every labelled object of every scene, its surface is the set of 5 cm voxels of its
ground-truth points (SynthRooms ``<scene>_scene.ply``, or the ScanNet labelled mesh). A frame
*covers* the voxels its depth pixels of that instance fall in (``instance-filt``); an object's
single-frame coverage is the best one frame reaches, its stream coverage the union over all
keyframes. Printed and saved per threshold: the fraction of objects whose coverage reaches it
in at least one single frame and over the whole stream. The table also lists how many
sequences each column of the online benchmark splits the set into (columns with the same
sequences would count one split twice).

    .venv/bin/python benchmarks/bench_valset.py --data data/synth_val12
    # -> benchmarks/results/valset_context.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.data.dataset import list_scenes, load_scene_ground_truth  # noqa: E402
from online3d.data.readers import ScanNetExportReader  # noqa: E402
from online3d.eval.benchmark import SETTINGS  # noqa: E402
from online3d.eval.provenance import provenance  # noqa: E402
from online3d.eval.sequences import split_sequences  # noqa: E402
from online3d.fileio import atomic_write_json  # noqa: E402
from online3d.geometry.camera import pixels_to_world  # noqa: E402

THRESHOLDS = (0.5, 0.7, 0.9)
VOXEL = 0.05


def _keys(points: np.ndarray) -> np.ndarray:
    """Voxel keys of (N, 3) world points at :data:`VOXEL` (unique int64 per voxel)."""
    c = np.floor(points / VOXEL).astype(np.int64) + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def scene_coverage(scene: Path, label_map: str | None = None) -> dict[int, tuple[float, float]]:
    """Per object instance: (best single-frame coverage, stream coverage) of its surface."""
    gt = load_scene_ground_truth(scene, label_map)
    surface: dict[int, np.ndarray] = {}
    for inst in np.unique(gt.box_instances):
        surface[int(inst)] = np.unique(_keys(gt.points[gt.instance == inst]))
    best = dict.fromkeys(surface, 0.0)
    seen: dict[int, set[int]] = {i: set() for i in surface}
    reader = ScanNetExportReader(scene, label_map=label_map)
    for frame in reader:
        if frame.instance is None:
            raise SystemExit(f"{scene}: frames have no instance-filt images")
        v, u = np.nonzero((frame.depth > 0) & (frame.instance > 0))
        pts = pixels_to_world(u, v, frame.depth[v, u], frame.K, frame.T_wc)
        keys, inst = _keys(pts), frame.instance[v, u]
        for i in np.unique(inst):
            i = int(i)
            if i not in surface:
                continue
            hit = np.intersect1d(keys[inst == i], surface[i])
            best[i] = max(best[i], len(hit) / len(surface[i]))
            seen[i].update(hit.tolist())
    return {i: (best[i], len(seen[i]) / len(surface[i])) for i in surface}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/valset_context.json")
    args = ap.parse_args()
    scenes = list_scenes(args.data)
    per_scene, single, stream, lengths = {}, [], [], []
    for scene in tqdm(scenes, desc="scenes"):
        cov = scene_coverage(scene)
        n = len(ScanNetExportReader(scene))
        lengths.append(n)
        per_scene[scene.name] = {
            "keyframes": n, "objects": len(cov),
            "single_frame": [round(c[0], 4) for c in cov.values()],
            "stream": [round(c[1], 4) for c in cov.values()],
        }  # fmt: skip
        single += [c[0] for c in cov.values()]
        stream += [c[1] for c in cov.values()]
    single_a, stream_a = np.array(single), np.array(stream)
    table = {
        f"{t:.1f}": {
            "single_frame": float((single_a >= t).mean()),
            "stream": float((stream_a >= t).mean()),
        }
        for t in THRESHOLDS
    }
    splits = {}
    for name, mode, value in SETTINGS:
        seqs = [tuple(r) for n in lengths for r in split_sequences(n, mode, value)]
        mean_len = float(np.mean([len(s) for s in seqs]))
        splits[name] = {"sequences": len(seqs), "mean_length": mean_len}
    print(f"{len(scenes)} scenes, {len(single)} objects, keyframes per stream "
          f"{min(lengths)}-{max(lengths)} (mean {np.mean(lengths):.0f})")  # fmt: skip
    print(f"{'surface covered >=':>20s} {'in one frame':>13s} {'over the stream':>16s}")
    for t, row in table.items():
        print(f"{t:>20s} {100 * row['single_frame']:12.1f}% {100 * row['stream']:15.1f}%")
    print(f"mean coverage: one frame {single_a.mean():.3f}, stream {stream_a.mean():.3f}")
    print(
        "benchmark columns: "
        + ", ".join(
            f"{k} {v['sequences']} seq (mean {v['mean_length']:.1f})" for k, v in splits.items()
        )
    )
    atomic_write_json(args.out, {
        "benchmark": "valset_context", "voxel": VOXEL, "scenes": len(scenes),
        "objects": len(single), "keyframes": lengths, "thresholds": table,
        "mean_single_frame": float(single_a.mean()), "mean_stream": float(stream_a.mean()),
        "splits": splits, "per_scene": per_scene,
        "provenance": provenance([], args.data, command=sys.argv),
    })  # fmt: skip
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
