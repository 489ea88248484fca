"""Scene pictures: z-buffer against a brute-force loop, class colours at known pixels, layout."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from PIL import Image

from online3d.data.classes import IGNORE_COLOR, SCANNET18, SCANNET20, SCANNET20_COLORS
from online3d.viz import render as R
from online3d.viz.plots import plot_benchmark, plot_latency
from online3d.viz.render import (
    ScenePanel,
    ceiling_clip_height,
    compose_scene_views,
    fit_projector,
    legend_entries,
    rasterize_points,
    render_frame_strip,
    render_panel_view,
    render_scene_views,
    view_axes,
)

FLOOR, CHAIR, TABLE20 = SCANNET20.index("floor"), SCANNET20.index("chair"), SCANNET20.index("table")
TABLE18 = SCANNET18.index("table")
CHAIR_BOX = (1.8, 1.3, 0.0, 2.2, 1.7, 0.8)
TABLE_BOX = np.array([[0.4, 2.0, 0.0, 1.4, 2.7, 0.75]])


def grid(x0: float, x1: float, y0: float, y1: float, z: float, step: float = 0.02) -> np.ndarray:
    x, y = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def chair_points() -> np.ndarray:
    x0, y0, z0, x1, y1, z1 = CHAIR_BOX
    return np.concatenate([grid(x0, x1, y0, y1, z) for z in np.arange(z0 + 0.05, z1 + 1e-6, 0.05)])


def synthetic_scene(ceiling: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Floor 4 x 3 m labelled floor, a chair block in the middle, optional ceiling at 2.6 m."""
    parts = [(grid(0, 4, 0, 3, 0.0), FLOOR), (chair_points(), CHAIR)]
    if ceiling:
        parts.append((grid(0, 4, 0, 3, 2.6), -1))
    pts = np.concatenate([p for p, _ in parts])
    lab = np.concatenate([np.full(len(p), c) for p, c in parts])
    return pts, lab


def pixel(img: np.ndarray, info: R.SceneRenderInfo, panel: int, view: str, xyz) -> np.ndarray:
    """Colour of the composed picture at the projection of world point ``xyz``."""
    u, v = info.projectors[view].project(np.array([xyz]))[0][0]
    x0, y0 = info.viewports[(panel, view)]
    return img[y0 + int(v), x0 + int(u)]


def test_rasterize_matches_brute_force_zbuffer():
    rng = np.random.default_rng(3)
    n, w, h = 300, 23, 17
    uv = rng.uniform([-2, -2], [w + 2, h + 2], size=(n, 2))
    depth = rng.uniform(0, 10, n)
    colors = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    for radius in (0, 1):
        img, zbuf = rasterize_points(uv, depth, colors, (w, h), radius=radius, background=(1, 2, 3))
        ref = np.tile(np.array([1, 2, 3], np.uint8), (h, w, 1))
        ref_z = np.full((h, w), np.inf)
        for i in range(n):
            for dv in range(-radius, radius + 1):
                for du in range(-radius, radius + 1):
                    x, y = math.floor(uv[i, 0]) + du, math.floor(uv[i, 1]) + dv
                    if 0 <= x < w and 0 <= y < h and depth[i] < ref_z[y, x]:
                        ref_z[y, x] = depth[i]
                        ref[y, x] = colors[i]
        np.testing.assert_array_equal(img, ref)
        np.testing.assert_array_equal(zbuf, ref_z)


def test_top_view_highest_point_wins_and_ceiling_clip():
    pts, lab = synthetic_scene(ceiling=True)
    panel = ScenePanel("gt", pts, lab)
    chair_top, far = (2.0, 1.5, 0.8), (0.5, 0.5, 0.0)
    img, info = compose_scene_views([panel], size_px=(240, 180), clip_z=2.0, legend=False)
    assert tuple(pixel(img, info, 0, "top", chair_top)) == tuple(SCANNET20_COLORS[CHAIR])
    assert tuple(pixel(img, info, 0, "top", far)) == tuple(SCANNET20_COLORS[FLOOR])
    img, info = compose_scene_views([panel], size_px=(240, 180), clip_z=None, legend=False)
    assert tuple(pixel(img, info, 0, "top", chair_top)) == tuple(IGNORE_COLOR)
    assert tuple(pixel(img, info, 0, "top", far)) == tuple(IGNORE_COLOR)
    img, info = compose_scene_views([panel], size_px=(240, 180), clip_z="auto", legend=False)
    assert info.clip_z == pytest.approx(2.3)
    assert tuple(pixel(img, info, 0, "top", chair_top)) == tuple(SCANNET20_COLORS[CHAIR])


def test_oblique_view_shows_chair_and_ceiling_only_without_clip():
    pts, lab = synthetic_scene(ceiling=True)
    panel = ScenePanel("gt", pts, lab)
    chair_top, above = (2.0, 1.5, 0.8), (2.0, 1.5, 2.6)
    img, info = compose_scene_views([panel], size_px=(240, 200), view="both", clip_z=2.0)
    assert set(info.viewports) == {(0, "top"), (0, "oblique")}
    assert tuple(pixel(img, info, 0, "oblique", chair_top)) == tuple(SCANNET20_COLORS[CHAIR])
    assert tuple(pixel(img, info, 0, "oblique", above)) != tuple(IGNORE_COLOR)
    img, info = compose_scene_views([panel], size_px=(240, 200), view="both", clip_z=None)
    assert tuple(pixel(img, info, 0, "oblique", above)) == tuple(IGNORE_COLOR)


def walls(step: float = 0.05) -> np.ndarray:
    """Four 2.6 m walls around the 4 x 3 m floor."""
    z = np.arange(0, 2.6, step)
    out = []
    for x in (0.0, 4.0):
        y, zz = np.meshgrid(np.arange(0, 3, step), z)
        out.append(np.stack([np.full(y.size, x), y.ravel(), zz.ravel()], 1))
    for y in (0.0, 3.0):
        x, zz = np.meshgrid(np.arange(0, 4, step), z)
        out.append(np.stack([x.ravel(), np.full(x.size, y), zz.ravel()], 1))
    return np.concatenate(out)


def test_ceiling_detection_ignores_wall_tops():
    room, _ = synthetic_scene(ceiling=False)
    assert ceiling_clip_height(np.concatenate([room, walls()])) is None
    ceiling = grid(0, 4, 0, 3, 2.6)
    top = ceiling_clip_height(np.concatenate([room, walls(), ceiling]))
    assert top == pytest.approx(2.6 - 0.3)
    stray = np.array([[1.0, 1.0, 4.0]] * 3)  # a few noisy points far above the ceiling
    assert ceiling_clip_height(np.concatenate([room, walls(), ceiling, stray])) == top


def test_oblique_cutaway_removes_near_walls_only():
    room, lab = synthetic_scene(ceiling=False)
    w = walls()
    panel = ScenePanel("gt", np.concatenate([room, w]), np.r_[lab, np.zeros(len(w), int)])
    chair_top, wall = (2.0, 1.5, 0.8), SCANNET20_COLORS[SCANNET20.index("wall")]
    img, info = compose_scene_views([panel], size_px=(240, 200), view="oblique", cutaway=None)
    assert tuple(pixel(img, info, 0, "oblique", chair_top)) == tuple(wall)  # a near wall hides it
    img, info = compose_scene_views([panel], size_px=(240, 200), view="oblique", cutaway=0.3)
    assert tuple(pixel(img, info, 0, "oblique", chair_top)) == tuple(SCANNET20_COLORS[CHAIR])
    far_wall = (2.0, 3.0, 2.0)  # the wall at y = 3 faces the viewer and stays
    assert tuple(pixel(img, info, 0, "oblique", far_wall)) == tuple(wall)


def test_box_wireframe_in_class_colour_along_outline():
    pts, lab = synthetic_scene(ceiling=False)
    panel = ScenePanel("pred", pts, lab, boxes=TABLE_BOX, box_classes=[TABLE18], box_scores=[0.5])
    proj = fit_projector(view_axes("top"), pts, (320, 240))
    img = render_panel_view(panel, proj)
    color = SCANNET20_COLORS[TABLE20]
    is_col = np.all(img == color, axis=-1)
    x0, y0, _, x1, y1, _ = TABLE_BOX[0]
    xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
    for xyz in [(x0, ym, 0), (x1, ym, 0), (xm, y0, 0)]:  # left, right, bottom edge midpoints
        u, v = proj.project(np.array([xyz]))[0][0].astype(int)
        assert is_col[v - 1 : v + 2, u - 1 : u + 2].any(), xyz
    uc, vc = proj.project(np.array([(xm, ym, 0)]))[0][0].astype(int)
    assert tuple(img[vc, uc]) == tuple(SCANNET20_COLORS[FLOOR])
    ua, va = proj.project(np.array([(x0, y0, 0), (x1, y1, 0)]))[0].T
    perimeter_px = 2 * (abs(ua[1] - ua[0]) + abs(va[1] - va[0]))
    assert is_col.sum() >= perimeter_px  # a line >= 1 px wide all around
    assert not is_col[: int(va[1]) - 15].any()  # nothing far above the box (label is text)


def test_legend_lists_exactly_the_classes_present():
    pts, lab = synthetic_scene(ceiling=True)
    a = ScenePanel("pred", pts, lab, boxes=TABLE_BOX, box_classes=[TABLE18])
    b = ScenePanel("rgb", pts, colors=np.zeros((len(pts), 3), np.uint8))
    entries = legend_entries([a, b])
    assert [(e.index, e.name) for e in entries] == [
        (FLOOR, "floor"),
        (CHAIR, "chair"),
        (TABLE20, "table"),
        (-1, "ignore"),
    ]
    assert entries[2].color == tuple(int(c) for c in SCANNET20_COLORS[TABLE20])
    assert legend_entries([b]) == []
    img, info = compose_scene_views([a, b], size_px=(160, 120), clip_z=2.0)
    assert info.legend == entries
    band = img[info.viewports[(0, "top")][1] + 120 :]  # below the panels
    for e in entries:  # each swatch is drawn in the legend band
        assert np.all(band == np.array(e.color, np.uint8), axis=-1).sum() >= 50, e.name


def test_png_size_and_layout(tmp_path):
    pts, lab = synthetic_scene(ceiling=False)
    panels = [ScenePanel(n, pts, lab, text="mIoU 41.2") for n in ("online", "single", "gt")]
    w, h = 200, 150
    for view, n_views in (("top", 1), ("both", 2)):
        out = render_scene_views(
            panels, tmp_path / f"s_{view}.png", title="t", size_px=(w, h), view=view
        )
        with Image.open(out) as im:
            size = im.size
        legend_h = R.LEGEND_ROW_H + R.PANEL_GAP  # two classes fit one legend row
        want_h = (
            R.PANEL_GAP
            + R.TITLE_H
            + R.HEADER_H
            + n_views * h
            + (n_views - 1) * R.PANEL_GAP
            + R.PANEL_GAP
            + legend_h
        )
        assert size == (3 * w + 4 * R.PANEL_GAP, want_h)
        img, info = compose_scene_views(panels, title="t", size_px=(w, h), view=view)
        assert img.shape == (size[1], size[0], 3) and info.size == size
        assert len(info.viewports) == 3 * n_views


def test_panel_validation_errors():
    pts, lab = synthetic_scene(ceiling=False)
    with pytest.raises(ValueError, match="labels must have shape"):
        ScenePanel("x", pts, lab[:-1])
    with pytest.raises(ValueError, match="box_classes"):
        ScenePanel("x", pts, boxes=TABLE_BOX)
    with pytest.raises(ValueError, match="SCANNET18"):
        ScenePanel("x", pts, boxes=TABLE_BOX, box_classes=[18])
    with pytest.raises(ValueError, match="NaN"):
        ScenePanel("x", np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="view must be"):
        compose_scene_views([ScenePanel("x", pts)], view="side")  # type: ignore[arg-type]


def test_200k_points_render_fast():
    """A loose guard against an accidental per-point Python path (typical: ~0.15 s)."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0, 0], [6, 5, 2.8], size=(200_000, 3))
    panel = ScenePanel("big", pts, rng.integers(-1, 20, len(pts)))
    for view in ("top", "oblique"):
        proj = fit_projector(view_axes(view), pts, (480, 480))
        render_panel_view(panel, proj)  # warm-up (font loading)
        t = time.perf_counter()
        render_panel_view(panel, proj)
        assert time.perf_counter() - t < 3.0


def test_frame_strip_overlay(tmp_path):
    rgb = np.full((40, 60, 3), 100, np.uint8)
    lab = np.full((40, 60), -1)
    lab[:, 30:] = CHAIR
    out = render_frame_strip([rgb, rgb], [lab, lab], tmp_path / "strip.png", height=40, alpha=0.5)
    with Image.open(out) as im:
        img = np.asarray(im.convert("RGB"))
    assert img.shape == (40 + 2 * R.PANEL_GAP, 2 * 60 + 3 * R.PANEL_GAP, 3)
    y, x = R.PANEL_GAP + 20, R.PANEL_GAP
    want = np.rint(0.5 * 100 + 0.5 * SCANNET20_COLORS[CHAIR].astype(float))
    assert tuple(img[y, x + 10]) == (100, 100, 100)
    np.testing.assert_allclose(img[y, x + 45], want, atol=1)
    with pytest.raises(ValueError, match="one label image per frame"):
        render_frame_strip([rgb, rgb], [lab], tmp_path / "bad.png")


def test_plots_write_pngs_and_reject_malformed_input(tmp_path):
    table = {
        "columns": ["1 seq", "5 seq", "len 5"],
        "metric": "mIoU",
        "rows": {"online": [41.2, 40.0, None], "single-view": [30.1, 29.5, 28.0]},
    }
    out = plot_benchmark(table, tmp_path / "bench.png")
    assert out.stat().st_size > 0 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lat = {"keyframes": [10, 50, 200], "series": {"online": [12.0, 14.0, 15.0], "a": [8, 40, 300]}}
    out = plot_latency(lat, tmp_path / "lat.png")
    assert out.stat().st_size > 0 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="'columns'"):
        plot_benchmark({"rows": {"a": [1]}}, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"rows\['online'\].*3 numbers"):
        plot_benchmark({**table, "rows": {"online": [1.0, 2.0]}}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="not a number"):
        plot_benchmark({**table, "rows": {"online": [1.0, "x", 2.0]}}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="positive"):
        plot_latency({**lat, "series": {"a": [1.0, 0.0, 2.0]}}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="keyframes"):
        plot_latency({"series": lat["series"]}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_learning_curve_draws_the_training_loss_and_checks_its_length(tmp_path):
    from online3d.viz.plots import plot_learning_curve

    curve = {
        "steps": [1500, 3000, 4500, 6000],
        "rows": {"1 seq": [19.2, 27.1, 40.0, 45.5]},
        "metric": "mAP@0.25 (%)",
        "baselines": {"shipped": {"1 seq": 19.2}},
        "train_loss": [2.1, 1.7, None, 1.2],
        "xlabel": "training steps",
    }
    out = plot_learning_curve(curve, tmp_path / "curve.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="train_loss has 2 values for 4 steps"):
        plot_learning_curve({**curve, "train_loss": [1.0, 2.0]}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
