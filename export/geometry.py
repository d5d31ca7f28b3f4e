"""Differentiable geometry for self-supervised SfM (SC-SfMLearner's losses), in reeffield's
conventions: OpenCV camera frame, pixel centres at integer coordinates, pose[k] = T_cam_k <- cam_k+1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def pixel_grid(H: int, W: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Homogeneous pixel coordinates -- [3, H*W] (u, v, 1), centres at integers."""
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=device), torch.arange(W, dtype=dtype, device=device),
                          indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(H * W, dtype=dtype, device=device)], 0)


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """depth -- [B, H, W], K -- [B, 3, 3] -> camera points -- [B, 3, H*W]."""
    B, H, W = depth.shape
    rays = torch.linalg.inv(K) @ pixel_grid(H, W, depth.dtype, depth.device)[None]
    return rays * depth.reshape(B, 1, -1)


def project(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-6):
    """points -- [B, 3, N] -> pixel coordinates -- [B, 2, N] and depth -- [B, N]."""
    p = K @ points
    z = p[:, 2].clamp(min=eps)
    return p[:, :2] / z[:, None], points[:, 2]


def transform(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """T -- [B, 4, 4], points -- [B, 3, N] -> [B, 3, N]."""
    return T[:, :3, :3] @ points + T[:, :3, 3:]


def inverse_rigid(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms -- [B, 4, 4] (built by concatenation: in-place writes into a
    new tensor would put the autograd graph in a reference cycle)."""
    Ri = T[:, :3, :3].transpose(1, 2)
    top = torch.cat([Ri, -Ri @ T[:, :3, 3:]], 2)
    return torch.cat([top, T[:, 3:4, :]], 1)


def sample(img: torch.Tensor, uv: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Bilinear sample img -- [B, C, H, W] at pixel coordinates uv -- [B, 2, H*W] -> [B, C, H, W]
    (zeros outside)."""
    gx = 2.0 * (uv[:, 0] + 0.5) / W - 1.0  # align_corners=False: pixel centre i at (2i+1)/W - 1
    gy = 2.0 * (uv[:, 1] + 0.5) / H - 1.0
    grid = torch.stack([gx, gy], -1).reshape(uv.shape[0], H, W, 2)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def warp(src_img, src_depth, tgt_depth, T_tgt_src, K):
    """Warp the source frame into the target view (inverse warping, SC-SfMLearner style).

    src_img -- [B, C, H, W], src_depth / tgt_depth -- [B, H, W], T_tgt_src -- [B, 4, 4] maps source
    camera points into the target frame, K -- [B, 3, 3].
    Returns (warped image [B, C, H, W], depth of the target's points seen from the source
    [B, H, W], source depth sampled there [B, H, W], valid mask [B, H, W]).
    """
    B, C, H, W = src_img.shape
    pts_tgt = backproject(tgt_depth, K)
    pts_src = transform(inverse_rigid(T_tgt_src), pts_tgt)
    uv, z = project(pts_src, K)
    warped = sample(src_img, uv, H, W)
    sampled_depth = sample(src_depth[:, None], uv, H, W)[:, 0]
    valid = ((uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5) & (z > 1e-3))
    return warped, z.reshape(B, H, W), sampled_depth, valid.reshape(B, H, W).to(src_img.dtype)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM over 3x3 windows (reflection padded) -- [B, C, H, W]."""
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mx = F.avg_pool2d(x, 3, 1)
    my = F.avg_pool2d(y, 3, 1)
    sx = F.avg_pool2d(x * x, 3, 1) - mx * mx
    sy = F.avg_pool2d(y * y, 3, 1) - my * my
    sxy = F.avg_pool2d(x * y, 3, 1) - mx * my
    n = (2 * mx * my + C1) * (2 * sxy + C2)
    d = (mx * mx + my * my + C1) * (sx + sy + C2)
    return (n / d).clamp(-1, 1)


def photometric(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """0.15 L1 + 0.85 (1 - SSIM)/2 per pixel, mean over channels -- [B, H, W]."""
    l1 = (a - b).abs().mean(1)
    return 0.15 * l1 + 0.85 * ((1 - ssim(a, b)) / 2).mean(1)


def smoothness(depth: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity (monodepth2 / SC-SfMLearner)."""
    disp = 1.0 / depth[:, None]
    disp = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    dx = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    ix = (img[..., :, 1:] - img[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (img[..., 1:, :] - img[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()
