"""Photometric refinement of a relative pose (direct image alignment, Gauss–Newton on SE(3)).

The network's pose of a pair is a good start; aligning the two frames with the network's depth
takes out most of what is left. Pixels of frame k with texture and depth are lifted with their
depth, moved by the pose into frame k+1 and compared with k+1's intensities there; the pose is
updated to reduce the (Huber-weighted) intensity differences, coarse to fine. Depth stays fixed,
so the refined motion keeps the depth's scale.

Frames: gray float32 images (H, W) in [0, 1]; depth (H, W) of frame k; K 3x3;
T_k_k1 = T_cam_k <- cam_k+1 (the contract's pose).
"""

from __future__ import annotations

import cv2
import numpy as np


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


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return cv2.remap(img, u.astype(np.float32).reshape(1, -1), v.astype(np.float32).reshape(1, -1),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()


def _align_level(I0, I1, D0, K, T10, iters: int, max_points: int, huber: float):
    H, W = I0.shape
    gy, gx = np.gradient(I0)
    mag = np.hypot(gx, gy)
    ok = (D0 > 0) & np.isfinite(D0)
    ok[:2] = ok[-2:] = False
    ok[:, :2] = ok[:, -2:] = False
    cand = np.flatnonzero(ok & (mag > np.quantile(mag[ok], 0.5) if ok.any() else ok))
    if len(cand) < 50:
        return T10
    if len(cand) > max_points:
        cand = cand[np.linspace(0, len(cand) - 1, max_points).astype(int)]
    v, u = np.divmod(cand, W)
    d = D0.ravel()[cand].astype(np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], 1)
    ref = I0.ravel()[cand].astype(np.float64)
    g1y, g1x = np.gradient(I1)
    T = T10.copy()
    for _ in range(iters):
        Q = P @ T[:3, :3].T + T[:3, 3]
        z = Q[:, 2]
        good = z > 1e-3
        x, y, zz = Q[good, 0], Q[good, 1], z[good]
        pu = fx * x / zz + cx
        pv = fy * y / zz + cy
        inside = (pu > 1) & (pu < W - 2) & (pv > 1) & (pv < H - 2)
        if inside.sum() < 30:
            break
        x, y, zz, pu, pv = x[inside], y[inside], zz[inside], pu[inside], pv[inside]
        r = _bilinear(I1, pu, pv) - ref[good][inside]
        gxs = _bilinear(g1x, pu, pv) * fx
        gys = _bilinear(g1y, pu, pv) * fy
        iz = 1.0 / zz
        # d(pixel)/d(twist) for a left perturbation of T (point Q in frame k+1)
        J = np.stack([gxs * iz, gys * iz, -(gxs * x + gys * y) * iz * iz,
                      -(gxs * x * y) * iz * iz - gys * (1 + y * y * iz * iz),
                      gxs * (1 + x * x * iz * iz) + (gys * x * y) * iz * iz,
                      (-gxs * y + gys * x) * iz], 1)
        a = np.abs(r)
        w = np.where(a < huber, 1.0, huber / np.maximum(a, 1e-12))
        Hm = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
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
    a lower photometric error."""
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
    before = photometric_error(gray_k, gray_k1, depth_k, K, T10)
    T = T10
    for I0, I1, D0, Kl in reversed(pyr):
        T = _align_level(I0, I1, D0, Kl, T, iters, max_points, huber)
    after = photometric_error(gray_k, gray_k1, depth_k, K, T)
    return np.linalg.inv(T) if after <= before else T_k_k1


def photometric_error(I0, I1, D0, K, T10, max_points: int = 8000) -> float:
    """Mean absolute intensity difference of frame k's pixels moved into frame k+1 by T10."""
    H, W = I0.shape
    idx = np.flatnonzero(D0 > 0)
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).astype(int)]
    v, u = np.divmod(idx, W)
    d = D0.ravel()[idx].astype(np.float64)
    P = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], 1)
    Q = P @ T10[:3, :3].T + T10[:3, 3]
    z = np.maximum(Q[:, 2], 1e-6)
    pu = K[0, 0] * Q[:, 0] / z + K[0, 2]
    pv = K[1, 1] * Q[:, 1] / z + K[1, 2]
    inside = (Q[:, 2] > 1e-3) & (pu > 0) & (pu < W - 1) & (pv > 0) & (pv < H - 1)
    if inside.sum() < 30:
        return np.inf
    r = _bilinear(I1, pu[inside], pv[inside]) - I0.ravel()[idx][inside]
    return float(np.mean(np.abs(r)))
