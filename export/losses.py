"""SC-SfMLearner losses over a window, plus optional supervision where ground truth exists.

Self-supervised (what a user runs on their own videos): photometric 0.15·L1 + 0.85·SSIM with the
self-discovered mask (1 - geometric inconsistency) and the identity auto-mask, edge-aware
smoothness 0.1, geometric consistency 0.5 — both directions of every consecutive pair.
Supervised (synthetic dives): L1 of log depth against GT, and pose error against GT poses;
optionally the multi-scale gradient matching of the log-depth residual (MiDaS's term): it scores
only how the error changes between neighbouring pixels, so it asks for the depth steps at colony
edges that an L1 spreads over a few pixels (and the fusion then smears along the ray).
Uncertainty: a Laplace negative log-likelihood of the (detached) depth error — the GT error where
there is GT, the geometric-consistency residual elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .geometry import inverse_rigid, photometric, smoothness, warp


@dataclass(frozen=True)
class LossWeights:
    photo: float = 1.0
    smooth: float = 0.1
    geometry: float = 0.5
    sup_depth: float = 0.0  # > 0 uses GT depth where given
    sup_pose: float = 0.0  # > 0 uses GT poses where given
    sup_grad: float = 0.0  # > 0 adds gradient matching of the log-depth residual where GT is given
    uncertainty: float = 0.05
    auto_mask: bool = True
    self_mask: bool = True


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def gradient_matching(residual: torch.Tensor, mask: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """Mean |d residual / dx| + |d residual / dy| over pixel pairs that both have GT, at ``scales``
    strides 1, 2, 4, ... (each scale weighed alike). residual, mask -- [..., H, W]."""
    total = residual.new_zeros(())
    for s in range(scales):
        step = 2 ** s
        r, m = residual[..., ::step, ::step], mask[..., ::step, ::step]
        mx, my = m[..., :, 1:] * m[..., :, :-1], m[..., 1:, :] * m[..., :-1, :]
        gx = (r[..., :, 1:] - r[..., :, :-1]).abs() * mx
        gy = (r[..., 1:, :] - r[..., :-1, :]).abs() * my
        total = total + (gx.sum() + gy.sum()) / (mx.sum() + my.sum()).clamp(min=1.0)
    return total / scales


def pair_terms(img_t, img_s, depth_t, depth_s, T_t_s, K, w: LossWeights):
    """Losses of target t against source s. img -- [B, 3, H, W] in [0, 1]; depth -- [B, H, W];
    T_t_s -- [B, 4, 4] (source points -> target frame). Returns (photo, geometry, inconsistency)."""
    warped, z_src, d_src, valid = warp(img_s, depth_s, depth_t, T_t_s, K)
    diff_depth = ((z_src - d_src).abs() / (z_src + d_src).clamp(min=1e-6)).clamp(0, 1)
    photo = photometric(img_t, warped)
    mask = valid
    if w.auto_mask:
        identity = photometric(img_t, img_s)
        mask = mask * (photo < identity).to(photo.dtype)
    weight = (1 - diff_depth) if w.self_mask else torch.ones_like(photo)
    return _masked_mean(photo * weight, mask), _masked_mean(diff_depth, valid), diff_depth * valid


def window_loss(imgs, depth, uncertainty, pose, K, w: LossWeights, gt_depth=None, gt_pose=None, gt_valid=None):
    """imgs -- [B, N, 3, H, W] in [0, 1]; depth, uncertainty -- [B, N, H, W];
    pose -- [B, N-1, 4, 4] (pose[:, i] = T_i <- i+1); K -- [B, 3, 3];
    gt_depth -- [B, N, H, W] (0 = no GT); gt_pose like pose; gt_valid -- [B] bool (window has GT).
    Returns (total, dict of the terms as floats)."""
    B, N = imgs.shape[:2]
    photo = geo = smooth = 0.0
    # per-frame geometric residual for the uncertainty target: detached, kept in a list (slice
    # assignment into one tensor would tie every step's graph into a reference cycle that the
    # garbage collector frees too late: 60 MB a step)
    residual = [torch.zeros_like(depth[:, 0]) for _ in range(N)]
    for i in range(N - 1):
        T = pose[:, i]
        p1, g1, r1 = pair_terms(imgs[:, i], imgs[:, i + 1], depth[:, i], depth[:, i + 1], T, K, w)
        p2, g2, r2 = pair_terms(imgs[:, i + 1], imgs[:, i], depth[:, i + 1], depth[:, i], inverse_rigid(T), K, w)
        photo = photo + p1 + p2
        geo = geo + g1 + g2
        residual[i] = torch.maximum(residual[i], r1.detach())
        residual[i + 1] = torch.maximum(residual[i + 1], r2.detach())
    for i in range(N):
        smooth = smooth + smoothness(depth[:, i], imgs[:, i])
    pairs = 2 * (N - 1)
    terms = {"photo": photo / pairs, "geometry": geo / pairs, "smooth": smooth / N}
    total = w.photo * terms["photo"] + w.geometry * terms["geometry"] + w.smooth * terms["smooth"]
    err = torch.stack(residual, 1)
    if gt_depth is not None and w.sup_depth > 0:
        has = (gt_depth > 0).to(depth.dtype)
        if gt_valid is not None:
            has = has * gt_valid.to(depth.dtype)[:, None, None, None]
        signed = torch.log(depth.clamp(min=1e-4)) - torch.log(gt_depth.clamp(min=1e-4))
        log_err = signed.abs()
        terms["sup_depth"] = _masked_mean(log_err, has)
        total = total + w.sup_depth * terms["sup_depth"]
        if w.sup_grad > 0:
            terms["sup_grad"] = gradient_matching(signed, has)
            total = total + w.sup_grad * terms["sup_grad"]
        err = torch.where(has > 0, log_err.detach(), err)
    if gt_pose is not None and w.sup_pose > 0:
        sel = torch.ones(B, dtype=pose.dtype) if gt_valid is None else gt_valid.to(pose.dtype)
        d_rot = (pose[:, :, :3, :3] - gt_pose[:, :, :3, :3]).abs().mean((2, 3))
        d_trans = (pose[:, :, :3, 3] - gt_pose[:, :, :3, 3]).abs().mean(2)
        terms["sup_pose"] = ((d_rot + d_trans).mean(1) * sel).sum() / sel.sum().clamp(min=1.0)
        total = total + w.sup_pose * terms["sup_pose"]
    if w.uncertainty > 0:
        terms["uncertainty"] = (err / uncertainty + torch.log(uncertainty)).mean()
        total = total + w.uncertainty * terms["uncertainty"]
    return total, {k: float(v.detach() if torch.is_tensor(v) else v) for k, v in terms.items()}


def depthpose_distillation(depth, uncertainty, pose, t_depth, t_uncertainty, t_pose) -> torch.Tensor:
    """How far a depth-pose net's outputs are from a teacher's on the same window: L1 of log depth, of
    log uncertainty and (times 10, as the supervised pose term weighs it) of the poses' 3x4 [R | t].
    depth, uncertainty -- [B, N, H, W] positive; pose -- [B, N-1, 4, 4]; the teacher's alike."""
    d = (torch.log(depth.clamp(min=1e-4)) - torch.log(t_depth.clamp(min=1e-4))).abs().mean()
    u = (torch.log(uncertainty.clamp(min=1e-4)) - torch.log(t_uncertainty.clamp(min=1e-4))).abs().mean()
    p = (pose[..., :3, :] - t_pose[..., :3, :]).abs().mean()
    return d + u + 10.0 * p
