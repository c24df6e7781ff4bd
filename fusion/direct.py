"""Direct image alignment: a frame's motion from the last frame with depth, without PoseNet.

The live service (``fusion.live.LiveAnswers``) finds each frame's motion by warping the last frame
with depth into it: that frame's pixels, placed in 3D by its depth, are projected into the new
image under a motion, and Gauss-Newton moves the motion until the two images agree (brightness
brought to the same mean, and a wall point's taken to fall as 1 / its distance^2 from the tip,
where the light is). A coarse-to-fine pass over two decimated images costs a few milliseconds,
where PoseNet's network takes most of a frame's time on a slow CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from colde_core.geometry import axis_angle_to_matrix, orthonormalize

MAX_TURN_RAD = np.radians(3.0)
MAX_MOVE_REL = 0.1


@dataclass
class Alignment:
    T_cur_ref: np.ndarray
    """The motion found: points of the reference camera into the current one."""
    residual: float
    """Mean |grey difference| (0..1, both means brought to 0.5) over the points that land in the image."""
    share: float
    """Share of the reference's points that land inside the current image."""


def _grey(rgb: np.ndarray, stride: int) -> np.ndarray:
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255
    h, w = grey.shape
    return cv2.resize(grey, (max(1, w // stride), max(1, h // stride)), interpolation=cv2.INTER_AREA)


def _level_points(depth: np.ndarray, grey: np.ndarray, K: np.ndarray, stride: int, keep: int):
    """The reference's points at one level: (N, 3) in its camera, and their grey values; at most
    ``keep``, those where the image changes most (flat mucosa carries no signal)."""
    h, w = grey.shape
    d = depth[stride // 2 :: stride, stride // 2 :: stride][:h, :w]
    mag = np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)) + np.abs(cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3))
    v, u = np.nonzero(d > 0)
    if len(v) > keep:
        best = np.argpartition(-mag[v, u], keep)[:keep]
        v, u = v[best], u[best]
    z = d[v, u].astype(np.float64)
    x = ((u + 0.5) * stride - 0.5 - K[0, 2]) / K[0, 0] * z
    y = ((v + 0.5) * stride - 0.5 - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1), grey[v, u].astype(np.float64)


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    mu, mv = u.astype(np.float32).reshape(-1, 1), v.astype(np.float32).reshape(-1, 1)
    return cv2.remap(image, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0).ravel()


def align(
    ref_depth: np.ndarray,
    ref_rgb: np.ndarray,
    rgb: np.ndarray,
    K: np.ndarray,
    T_guess: np.ndarray,
    levels: tuple[int, ...] = (36, 72),
    iterations: int = 4,
    keep: int = 600,
) -> Alignment:
    """``T_cur_ref`` that warps ``ref_rgb`` (with its depth) onto ``rgb``, from ``T_guess``; ``K``
    of the full-size images. Robust (Huber) Gauss-Newton on the left-multiplied motion, coarse to
    fine over the images decimated to about ``levels`` pixels wide, ``iterations`` steps each, on at
    most ``keep`` of the reference's points."""
    T = np.array(T_guess, np.float64)
    residual, share = 1.0, 0.0
    for level in levels:
        stride = max(1, round(rgb.shape[1] / level))
        g_ref, g_cur = _grey(ref_rgb, stride), _grey(rgb, stride)
        P, ref_vals = _level_points(ref_depth, g_ref, K, stride, keep)
        if len(P) < 12:
            continue
        gx = cv2.Sobel(g_cur, cv2.CV_32F, 1, 0, ksize=3) / 8
        gy = cv2.Sobel(g_cur, cv2.CV_32F, 0, 1, ksize=3) / 8
        fx, fy = K[0, 0] / stride, K[1, 1] / stride
        cx, cy = (K[0, 2] + 0.5) / stride - 0.5, (K[1, 2] + 0.5) / stride - 0.5
        r2_ref = (P * P).sum(1)
        best = None  # (residual, T) of the last motion that did not make the images agree less
        for _ in range(iterations):
            Q = P @ T[:3, :3].T + T[:3, 3]
            z = Q[:, 2]
            front = z > 1e-6
            zs = np.where(front, z, 1.0)
            u, v = fx * Q[:, 0] / zs + cx, fy * Q[:, 1] / zs + cy
            val = _sample(g_cur, u, v)
            ok = front & (val >= 0)
            share = float(ok.mean())
            if ok.sum() < 12:
                break
            Q, val, z = Q[ok], val[ok], z[ok]
            q2 = (Q * Q).sum(1)
            # the light rides on the tip: a wall point's brightness goes with 1 / its distance^2
            lit = ref_vals[ok] * r2_ref[ok] / q2
            gain, gain_ref = 0.5 / max(float(val.mean()), 1e-3), 0.5 / max(float(lit.mean()), 1e-3)
            r = val * gain - lit * gain_ref
            residual = float(np.abs(r).mean())
            if best is not None and residual > best[0]:  # the step made it worse: back, and on to the next level
                residual, T = best
                break
            best = residual, T
            a = _sample(gx, u[ok], v[ok]) * (gain * fx) / z  # d residual / d Q: the image's slope
            b = _sample(gy, u[ok], v[ok]) * (gain * fy) / z
            c = -(a * Q[:, 0] + b * Q[:, 1]) / z
            f = 2 * gain_ref * lit / q2  # the predicted brightness falls as the point moves away
            a, b, c = a + f * Q[:, 0], b + f * Q[:, 1], c + f * Q[:, 2]
            x, y, zq = Q[:, 0], Q[:, 1], Q[:, 2]
            # d Q / d (t, w) = [I, -[Q]x]: the rotation's columns are Q x (a, b, c)
            J = np.stack([a, b, c, y * c - zq * b, zq * a - x * c, x * b - y * a], 1)
            k = 1.345 * 1.25 * max(residual, 1e-4)
            w = np.minimum(1.0, k / np.maximum(np.abs(r), 1e-12))
            Jw = J * w[:, None]
            H, g = Jw.T @ J, Jw.T @ r
            try:
                delta = -np.linalg.solve(H + 1e-6 * np.trace(H) * np.eye(6), g)
            except np.linalg.LinAlgError:
                break
            step = np.eye(4)  # at most MAX_TURN_RAD and MAX_MOVE_REL of the points' mean depth a step
            turn, move = float(np.linalg.norm(delta[3:])), float(np.linalg.norm(delta[:3]))
            limit = MAX_MOVE_REL * float(z.mean())
            step[:3, :3] = axis_angle_to_matrix(delta[3:] * min(1.0, MAX_TURN_RAD / max(turn, 1e-12)))
            step[:3, 3] = delta[:3] * min(1.0, limit / max(move, 1e-12))
            T = step @ T
            if np.linalg.norm(delta[3:]) < 1e-5 and np.linalg.norm(delta[:3]) < 1e-5 * float(z.mean()):
                break
    return Alignment(orthonormalize(T), residual, share)
