"""A PNG a person can read: the mesh from the side with holes circled and numbered, the
camera path, and the unrolled wall (seen / hole / not judged). Rendered by Open3D ray
casting, so it needs no display or GPU."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from fusion.holes import OUT_OF_RANGE, SEEN, UNSEEN, HoleReport, coverage_text

HOLE = (230, 40, 40)
PATH = (250, 210, 40)
MAX_RAY_CAST_TRIANGLES = 1_500_000
"""Larger maps are drawn as points (``render_points``): building the ray caster's tree over a
10-minute session's 4.4 million triangles took 3.3 s of the report's time here."""


def _view(points: np.ndarray):
    centre = points.mean(0)
    _, _, Vt = np.linalg.svd(points - centre, full_matrices=False)
    along, side = Vt[0], Vt[2]
    extent = np.abs((points - centre) @ along).max() * 2
    width2 = np.abs((points - centre) @ Vt[1]).max() * 2
    dist = max(extent, width2 * 1.4) / 2 / np.tan(np.radians(20)) * 1.15
    eye = centre + side * dist
    up = np.cross(along, side)
    return centre, eye, up


def render_mesh(
    vertices, triangles, colors, width=640, height=400, poses=None, report: HoleReport | None = None
) -> np.ndarray:
    img = np.full((height, width, 3), 24, np.uint8)
    if len(triangles) == 0:
        cv2.putText(img, "no surface yet", (20, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (200, 200, 200), 2)
        return img
    sample = vertices[:: max(1, len(vertices) // 200_000)].astype(np.float64)  # the view needs no more
    centre, eye, up = _view(sample)
    view_dir = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(view_dir, up)
    f = (height / 2) / np.tan(np.radians(20))

    def to_px(p):
        d = np.asarray(p, np.float64) - eye
        z = d @ view_dir
        return np.stack([width / 2 + f * (d @ right) / z, height / 2 - f * (d @ up) / z], -1)

    if len(triangles) > MAX_RAY_CAST_TRIANGLES:
        render_points(img, vertices, colors, eye, view_dir, right, up, f)
    else:
        ray_cast(img, vertices, triangles, colors, centre, eye, up)

    if poses is not None and len(poses) > 1:
        pts = to_px(np.asarray(poses)[:, :3, 3]).astype(np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, PATH, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(x) for x in pts[-1]), 5, PATH, -1)
    if report is not None:
        for k, h in enumerate(report.holes[:20], 1):
            u, v = to_px(h.center)
            radius = int(
                np.clip(f * np.sqrt(h.area / np.pi) / max(1e-6, (np.asarray(h.center) - eye) @ view_dir), 6, 60)
            )
            cv2.circle(img, (int(u), int(v)), radius, HOLE, 2, cv2.LINE_AA)
            cv2.putText(
                img, str(h.id), (int(u) + radius + 2, int(v)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, HOLE, 1, cv2.LINE_AA
            )
    return img


def ray_cast(img: np.ndarray, vertices, triangles, colors, centre, eye, up) -> None:
    """The mesh into ``img`` by Open3D's ray caster, shaded by the angle to the view."""
    height, width = img.shape[:2]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(vertices.astype(np.float32)), o3c.Tensor(triangles.astype(np.uint32)))
    rays = scene.create_rays_pinhole(
        fov_deg=40.0, center=centre.tolist(), eye=eye.tolist(), up=up.tolist(), width_px=width, height_px=height
    )
    hit = scene.cast_rays(rays)
    tri = hit["primitive_ids"].numpy().astype(np.int64)
    ok = hit["t_hit"].numpy() < np.inf
    normal = hit["primitive_normals"].numpy()
    direction = rays.numpy()[..., 3:]
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    shade = 0.35 + 0.65 * np.abs((normal * direction).sum(-1))
    base = colors[triangles[np.where(ok, tri, 0)]].mean(axis=-2) if len(colors) else np.full((height, width, 3), 0.7)
    rgb = np.clip(base * shade[..., None] * 255, 0, 255)
    img[ok] = rgb[ok].astype(np.uint8)


def render_points(img: np.ndarray, vertices, colors, eye, view_dir, right, up, f: float) -> None:
    """The mesh's vertices into ``img`` as 2 x 2 pixel splats, the nearest in front, darker with
    distance: a large map's picture without building a ray caster's tree."""
    height, width = img.shape[:2]
    d = vertices.astype(np.float32) - eye.astype(np.float32)
    z = d @ view_dir.astype(np.float32)
    u = (width / 2 + f * (d @ right.astype(np.float32)) / z).astype(np.int32)
    v = (height / 2 - f * (d @ up.astype(np.float32)) / z).astype(np.int32)
    keep = (z > 0) & (u >= 0) & (u < width - 1) & (v >= 0) & (v < height - 1)
    order = np.flatnonzero(keep)[np.argsort(-z[keep], kind="stable")]  # far first: the nearest is written last
    near, far = np.percentile(z[keep], [2, 98]) if keep.any() else (1.0, 2.0)
    shade = 1.0 - 0.55 * np.clip((z[order] - near) / max(far - near, 1e-6), 0, 1)
    base = colors[order] if len(colors) else np.full((len(order), 3), 0.7, np.float32)
    rgb = np.clip(base * shade[:, None] * 255, 0, 255).astype(np.uint8)
    for du in (0, 1):
        for dv in (0, 1):
            img[v[order] + dv, u[order] + du] = rgb


def render_unrolled(report: HoleReport, width=240, height=400) -> np.ndarray:
    img = np.full((height, width, 3), 24, np.uint8)
    if report.grid is None:
        return img
    colours = np.zeros((3, 3), np.uint8)
    colours[OUT_OF_RANGE], colours[SEEN], colours[UNSEEN] = (50, 50, 60), (170, 170, 170), HOLE
    grid = colours[report.grid]
    top = 40
    img[top:] = cv2.resize(grid, (width, height - top), interpolation=cv2.INTER_NEAREST)
    cv2.putText(img, "unrolled wall", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (230, 230, 230), 1, cv2.LINE_AA)
    cv2.putText(
        img, "angle ->, path distance v", (6, 32), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (200, 200, 200), 1, cv2.LINE_AA
    )
    return img


def picture(vertices, triangles, colors, poses, report: HoleReport, title: str = "") -> np.ndarray:
    """RGB (H, W, 3) uint8: mesh with holes | unrolled wall, with a caption line."""
    left = render_mesh(vertices, triangles, colors, poses=poses, report=report)
    right = render_unrolled(report, height=left.shape[0])
    img = np.concatenate([left, right], axis=1)
    cov = report.coverage
    caption = (
        f"{title}  coverage {coverage_text(cov)}  holes {cov.get('holes', 0)} "
        " (red: unsurveyed wall, yellow: camera path)"
    )
    bar = np.full((28, img.shape[1], 3), 12, np.uint8)
    cv2.putText(bar, caption.strip(), (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (235, 235, 235), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)
