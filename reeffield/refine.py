"""Photometric refinement of a relative pose (direct image alignment, Gauss–Newton on SE(3)).

The network's pose of a pair is a good start; aligning the two frames with the network's depth
takes out most of what is left. Pixels of frame k with texture and depth are lifted with their
depth, moved by the pose into frame k+1 and compared with k+1's intensities there; the pose is
updated to reduce the (Huber-weighted) intensity differences, coarse to fine. Depth stays fixed,
so the refined motion keeps the depth's scale.

Frames: gray float32 images (H, W) in [0, 1]; depth (H, W) of frame k; K 3x3;
T_k_k1 = T_cam_k <- cam_k+1 (the contract's pose).

The per-point work (transform, project, bilinear samples, Jacobian, Huber weight, the 6x6 normal
equations) runs in one numba loop: as numpy array passes it was most of the depth/pose stage's
Python time (pyinstrument profile of reeffield map on a 20 s dive).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit


def gray(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) u1 RGB -> (H, W) f4 in [0, 1]: the images photometric alignment compares."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


# a refined pose must keep in frame k+1's view at least this share of the points the pose it
# started from kept there (see refine_pose)
MIN_VIEW_KEPT = 0.9


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """Twist (v, w) -> 4x4 rigid transform."""
    v, w = xi[:3], xi[3:]
    th = np.linalg.norm(w)
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-9:
        R = np.eye(3) + W
        V = np.eye(3)
    else:
        A = np.sin(th) / th
        B = (1 - np.cos(th)) / th ** 2
        C = (1 - A) / th ** 2
        R = np.eye(3) + A * W + B * W @ W
        V = np.eye(3) + B * W + C * W @ W
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ v
    return T


@njit(cache=True, inline="always")
def _lerp2(v00, v01, v10, v11, ax, ay):
    """Bilinear blend of a cell's corner values (row, column) at fractions (ax across, ay down)."""
    return (v00 + (v01 - v00) * ax) * (1.0 - ay) + (v10 + (v11 - v10) * ax) * ay


@njit(cache=True, inline="always")
def _sample(img, u, v):
    """Bilinear sample of img (H, W) at (u, v); needs 0 <= u < W-1, 0 <= v < H-1."""
    x0 = int(math.floor(u))
    y0 = int(math.floor(v))
    return _lerp2(img[y0, x0], img[y0, x0 + 1], img[y0 + 1, x0], img[y0 + 1, x0 + 1], u - x0, v - y0)


@njit(cache=True, inline="always")
def _sample_grad(img, u, v):
    """Bilinear samples at (u, v) of img and of its central-difference gradients (as np.gradient
    gives them inside the image); needs 1 <= u < W-2, 1 <= v < H-2."""
    x0 = int(math.floor(u))
    y0 = int(math.floor(v))
    ax = u - x0
    ay = v - y0
    i00 = img[y0, x0]
    i01 = img[y0, x0 + 1]
    i10 = img[y0 + 1, x0]
    i11 = img[y0 + 1, x0 + 1]
    gx = _lerp2(i01 - img[y0, x0 - 1], img[y0, x0 + 2] - i00, i11 - img[y0 + 1, x0 - 1], img[y0 + 1, x0 + 2] - i10,
                ax, ay)
    gy = _lerp2(i10 - img[y0 - 1, x0], i11 - img[y0 - 1, x0 + 1], img[y0 + 2, x0] - i00, img[y0 + 2, x0 + 1] - i01,
                ax, ay)
    return _lerp2(i00, i01, i10, i11, ax, ay), 0.5 * gx, 0.5 * gy


@njit(cache=True, fastmath=True)
def _normal_equations(P, ref, T, I1, fx, fy, cx, cy, huber, Hm, g):
    """Huber-weighted Gauss-Newton system of the points P (n, 3) of frame k moved by T (4x4, k -> k+1).

    Hm (6, 6) and g (6,) are filled with J^T W J and J^T W r, J = d(intensity)/d(twist) for a left
    perturbation of T, r = I1(projection) - ref. Points behind the camera or within 1 pixel of the
    border are left out. Returns how many points were used.
    """
    H, W = I1.shape
    acc = np.zeros(27)  # 21 of the upper triangle of Hm, then g
    n = 0
    for k in range(P.shape[0]):
        px, py, pz = P[k, 0], P[k, 1], P[k, 2]
        x = T[0, 0] * px + T[0, 1] * py + T[0, 2] * pz + T[0, 3]
        y = T[1, 0] * px + T[1, 1] * py + T[1, 2] * pz + T[1, 3]
        z = T[2, 0] * px + T[2, 1] * py + T[2, 2] * pz + T[2, 3]
        if z <= 1e-3:
            continue
        iz = 1.0 / z
        pu = fx * x * iz + cx
        pv = fy * y * iz + cy
        if not (pu > 1.0 and pu < W - 2 and pv > 1.0 and pv < H - 2):
            continue
        val, gxs, gys = _sample_grad(I1, pu, pv)
        r = val - ref[k]
        gxs *= fx
        gys *= fy
        j0 = gxs * iz
        j1 = gys * iz
        j2 = -(gxs * x + gys * y) * iz * iz
        j3 = -(gxs * x * y) * iz * iz - gys * (1.0 + y * y * iz * iz)
        j4 = gxs * (1.0 + x * x * iz * iz) + (gys * x * y) * iz * iz
        j5 = (-gxs * y + gys * x) * iz
        a = abs(r)
        w = 1.0 if a < huber else huber / max(a, 1e-12)
        J = (j0, j1, j2, j3, j4, j5)
        q = 0
        for i in range(6):
            wi = w * J[i]
            acc[21 + i] += wi * r
            for j in range(i, 6):
                acc[q] += wi * J[j]
                q += 1
        n += 1
    q = 0
    for i in range(6):
        g[i] = acc[21 + i]
        for j in range(i, 6):
            Hm[i, j] = acc[q]
            Hm[j, i] = acc[q]
            q += 1
    return n


@njit(cache=True)
def _mean_abs_residual(P, ref, T, I1, fx, fy, cx, cy):
    """(mean |I1(projection of T P) - ref|, points inside the image) for points P (n, 3) of frame k."""
    H, W = I1.shape
    total = 0.0
    n = 0
    for k in range(P.shape[0]):
        px, py, pz = P[k, 0], P[k, 1], P[k, 2]
        z = T[2, 0] * px + T[2, 1] * py + T[2, 2] * pz + T[2, 3]
        if z <= 1e-3:
            continue
        x = T[0, 0] * px + T[0, 1] * py + T[0, 2] * pz + T[0, 3]
        y = T[1, 0] * px + T[1, 1] * py + T[1, 2] * pz + T[1, 3]
        pu = fx * x / z + cx
        pv = fy * y / z + cy
        if not (pu > 0.0 and pu < W - 1 and pv > 0.0 and pv < H - 1):
            continue
        total += abs(_sample(I1, pu, pv) - ref[k])
        n += 1
    return (total / n if n > 0 else np.inf), n


def _lift(cand: np.ndarray, W: int, D0: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (flat indices into an image of width W) lifted with their depth: (n, 3) f8, frame k."""
    v, u = np.divmod(cand, W)
    d = D0.ravel()[cand].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], 1)


def _align_level(I0, I1, D0, K, T10, iters: int, max_points: int, huber: float):
    W = I0.shape[1]
    gy, gx = np.gradient(I0)
    mag = np.hypot(gx, gy)
    ok = (D0 > 0) & np.isfinite(D0)
    ok[:2] = ok[-2:] = False
    ok[:, :2] = ok[:, -2:] = False
    cand = np.flatnonzero(ok & (mag > np.median(mag[ok])) if ok.any() else ok)
    if len(cand) < 50:
        return T10
    if len(cand) > max_points:
        cand = cand[np.linspace(0, len(cand) - 1, max_points).astype(int)]
    P = _lift(cand, W, D0, K)
    ref = I0.ravel()[cand].astype(np.float64)
    I1 = np.ascontiguousarray(I1, np.float32)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    Hm = np.empty((6, 6))
    g = np.empty(6)
    T = T10.copy()
    for _ in range(iters):
        if _normal_equations(P, ref, T, I1, fx, fy, cx, cy, huber, Hm, g) < 30:
            break
        try:
            step = -np.linalg.solve(Hm + 1e-6 * np.eye(6) * np.trace(Hm) / 6, g)
        except np.linalg.LinAlgError:
            break
        T = _exp_se3(step) @ T
        if np.linalg.norm(step) < 1e-6:
            break
    return T


def refine_pose(gray_k: np.ndarray, gray_k1: np.ndarray, depth_k: np.ndarray, K: np.ndarray, T_k_k1: np.ndarray,
                iters: int = 8, levels: int = 2, max_points: int = 4000, huber: float = 0.04) -> np.ndarray:
    """Refined T_cam_k <- cam_k+1. Falls back to the input if the alignment does not converge to
    a lower photometric error, or turns more than a tenth of the points out of frame k+1's view."""
    T10 = np.linalg.inv(T_k_k1)  # aligns frame k's points into frame k+1
    pyr = [(gray_k, gray_k1, depth_k, K.astype(np.float64))]
    for _ in range(levels - 1):
        I0, I1, D0, Kl = pyr[-1]
        S = np.diag([0.5, 0.5, 1.0])
        Kn = S @ Kl
        Kn[0, 2] = (Kl[0, 2] + 0.5) * 0.5 - 0.5
        Kn[1, 2] = (Kl[1, 2] + 0.5) * 0.5 - 0.5
        pyr.append((cv2.pyrDown(I0), cv2.pyrDown(I1), cv2.resize(D0, (I0.shape[1] // 2 + I0.shape[1] % 2,
                                                                          I0.shape[0] // 2 + I0.shape[0] % 2),
                                                                 interpolation=cv2.INTER_NEAREST), Kn))
    before, seen_before = _photometric(gray_k, gray_k1, depth_k, K, T10)
    T = T10
    for I0, I1, D0, Kl in reversed(pyr):
        T = _align_level(I0, I1, D0, Kl, T, iters, max_points, huber)
    after, seen_after = _photometric(gray_k, gray_k1, depth_k, K, T)
    # the error is a mean over the points that stay in view, so a pose that turns most of them out
    # of the image can "win" on the few left (dive 2100 at 15 fps: a 0.1 degree step of the network
    # refined into a 59 degree turn); such a pose is not an improvement, whatever its mean
    keeps_view = seen_after >= MIN_VIEW_KEPT * seen_before
    return np.linalg.inv(T) if after <= before and keeps_view else T_k_k1


def photometric_error(I0, I1, D0, K, T10, max_points: int = 8000) -> float:
    """Mean absolute intensity difference of frame k's pixels moved into frame k+1 by T10."""
    return _photometric(I0, I1, D0, K, T10, max_points)[0]


def _photometric(I0, I1, D0, K, T10, max_points: int = 8000) -> tuple[float, int]:
    """(mean absolute intensity difference, how many of the sampled pixels of frame k land inside
    frame k+1) for frame k's pixels moved by T10; the mean is inf when fewer than 30 do."""
    W = I0.shape[1]
    idx = np.flatnonzero(D0 > 0)
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).astype(int)]
    P = _lift(idx, W, D0, K)
    ref = I0.ravel()[idx].astype(np.float64)
    err, n = _mean_abs_residual(P, ref, np.asarray(T10, np.float64), np.ascontiguousarray(I1, np.float32),
                                float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    return (float(err) if n >= 30 else float("inf")), int(n)
