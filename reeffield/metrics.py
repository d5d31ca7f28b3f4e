"""Error metrics, measured the way the field measures them — written once, used by ``reeffield eval``,
``export/`` and ``bench/``.

- trajectory: ATE RMSE after Sim(3) Umeyama alignment (absolute and % of path length), RPE; a
  Sim(3) from whole camera poses (centres and viewing directions) to move clouds into the truth;
- depth: AbsRel, RMSE, δ<1.25 (after median scaling for relative depth);
- segmentation: pixel accuracy, mean class accuracy, per-class accuracy, confusion matrix;
- spatial accuracy: mean absolute relative error of marker distances after scaling the estimate by
  mean(d̂)/mean(d), as DeepReefMap's Table 1;
- cover: per-class absolute error in percentage points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares (s, R, t) with dst ≈ s R src + t (Umeyama 1991). src, dst (N, 3)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var) if with_scale and var > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def umeyama_views(est: np.ndarray, gt: np.ndarray, distance: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Sim(3) (s, R, t) taking estimated camera poses onto the true ones, with their orientations.

    est, gt (N, 4, 4) T_world_cam of the same frames; distance: how far the cameras look (GT units,
    e.g. the median true depth). Camera centres alone leave the rotation about a straight path free
    (a transect is nearly a line), and at a viewing distance D an error of θ there moves the whole
    cloud by about D·θ. So each camera adds a second point, a distance D along its optical axis
    (D / s in the estimate's units, s from the centres first), and Umeyama fits centres and those
    points together: a rotation that turns the views away costs what it would cost the cloud.
    """
    est = np.asarray(est, np.float64)
    gt = np.asarray(gt, np.float64)
    s0, _, _ = umeyama(est[:, :3, 3], gt[:, :3, 3])
    src = np.concatenate([est[:, :3, 3], est[:, :3, 3] + (distance / s0) * est[:, :3, 2]])
    dst = np.concatenate([gt[:, :3, 3], gt[:, :3, 3] + distance * gt[:, :3, 2]])
    return umeyama(src, dst)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees) of a rotation matrix."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def path_length(positions: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


@dataclass
class TrajectoryError:
    ate_rmse: float  # in the ground truth's units (metres)
    ate_percent: float  # of the GT path length
    rpe_trans: float  # RMSE of the relative translation error over `delta` frames (GT units)
    rpe_rot_deg: float
    scale: float  # Sim(3) scale applied to the estimate
    path_length: float
    n: int


def trajectory_error(gt: np.ndarray, est: np.ndarray, delta: int = 1, with_scale: bool = True) -> TrajectoryError:
    """gt, est (N, 4, 4) T_world_cam of the same frames (already associated)."""
    gt = np.asarray(gt, np.float64)
    est = np.asarray(est, np.float64)
    if len(gt) != len(est) or len(gt) < 2:
        raise ValueError("trajectories must have the same, >= 2, frames")
    s, R, t = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale)
    aligned = (s * (R @ est[:, :3, 3].T)).T + t
    err = np.linalg.norm(aligned - gt[:, :3, 3], axis=1)
    ate = float(np.sqrt((err ** 2).mean()))
    L = path_length(gt[:, :3, 3])
    # RPE on the aligned estimate
    est_al = est.copy()
    est_al[:, :3, :3] = R @ est[:, :3, :3]
    est_al[:, :3, 3] = aligned
    te, re = [], []
    for i in range(len(gt) - delta):
        dg = np.linalg.inv(gt[i]) @ gt[i + delta]
        de = np.linalg.inv(est_al[i]) @ est_al[i + delta]
        e = np.linalg.inv(dg) @ de
        te.append(np.linalg.norm(e[:3, 3]))
        re.append(rotation_angle_deg(e[:3, :3]))
    return TrajectoryError(ate, 100.0 * ate / L if L > 0 else float("nan"), float(np.sqrt(np.mean(np.square(te)))),
                           float(np.sqrt(np.mean(np.square(re)))), s, L, len(gt))


def associate(t_gt: np.ndarray, t_est: np.ndarray, max_dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i_gt, i_est) of frames whose timestamps agree within max_dt (nearest match)."""
    j = np.searchsorted(t_gt, t_est)
    j = np.clip(j, 1, len(t_gt) - 1)
    prev_closer = np.abs(t_gt[j - 1] - t_est) < np.abs(t_gt[j] - t_est)
    j = np.where(prev_closer, j - 1, j)
    ok = np.abs(t_gt[j] - t_est) <= max_dt
    return j[ok], np.flatnonzero(ok)


@dataclass
class DepthError:
    absrel: float
    rmse: float
    delta1: float
    scale: float


def depth_error(gt: np.ndarray, est: np.ndarray, median_scale: bool = True, max_depth: float = 20.0) -> DepthError:
    """Over pixels where gt > 0 (and < max_depth); est rescaled by median(gt)/median(est) if asked."""
    m = (gt > 0) & (gt < max_depth) & (est > 0)
    g, e = gt[m].astype(np.float64), est[m].astype(np.float64)
    s = float(np.median(g) / np.median(e)) if median_scale else 1.0
    e = e * s
    ratio = np.maximum(e / g, g / e)
    return DepthError(float(np.mean(np.abs(e - g) / g)), float(np.sqrt(np.mean((e - g) ** 2))),
                      float(np.mean(ratio < 1.25)), s)


def confusion(gt: np.ndarray, pred: np.ndarray, n: int, ignore: int = 255) -> np.ndarray:
    """(n, n) counts, rows = truth, columns = prediction (channel indices)."""
    g = gt.ravel().astype(np.int64)
    p = pred.ravel().astype(np.int64)
    keep = (g != ignore) & (g >= 0) & (g < n) & (p >= 0) & (p < n)
    return np.bincount(g[keep] * n + p[keep], minlength=n * n).reshape(n, n)


@dataclass
class SegmentationScores:
    pixel_accuracy: float
    mean_class_accuracy: float
    per_class: np.ndarray  # accuracy (recall) per class, NaN where the class never occurs
    pixels: np.ndarray  # true pixels per class


def segmentation_scores(conf: np.ndarray) -> SegmentationScores:
    total = conf.sum()
    per = np.full(len(conf), np.nan)
    rows = conf.sum(1)
    per[rows > 0] = conf.diagonal()[rows > 0] / rows[rows > 0]
    return SegmentationScores(float(conf.diagonal().sum() / total) if total else float("nan"),
                              float(np.nanmean(per)) if (rows > 0).any() else float("nan"), per, rows)


def marker_mare(est: dict[int, np.ndarray], pairs: list[tuple[int, int, float]]) -> dict:
    """The paper's spatial error: distances between estimated marker positions for the measured
    pairs (a, b, true distance), scaled by mean(d̂)/mean(d)... i.e. the estimate is scaled so its
    mean distance matches the true mean, then MARE = mean |d̂s - d| / d."""
    used = [(a, b, d) for a, b, d in pairs if a in est and b in est]
    if not used:
        return {"pairs": 0, "mare_percent": float("nan")}
    d_true = np.array([d for _, _, d in used])
    d_est = np.array([np.linalg.norm(np.asarray(est[a]) - np.asarray(est[b])) for a, b, _ in used])
    s = d_true.mean() / d_est.mean()
    rel = np.abs(d_est * s - d_true) / d_true
    return {"pairs": len(used), "of_pairs": len(pairs), "scale": float(s), "mare_percent": float(100 * rel.mean()),
            "max_percent": float(100 * rel.max())}


def cover_error(est: dict[int, float], truth: dict[int, float]) -> dict[int, float]:
    """Absolute error in percentage points per class id (union of both tables)."""
    return {c: abs(est.get(c, 0.0) - truth.get(c, 0.0)) for c in sorted(set(est) | set(truth))}
