"""TSDF fusion: reeffield's numba voxel-block TSDF vs Open3D's ScalableTSDFVolume, same frames.

    python -m bench.tsdf_bench            # writes bench/results/tsdf.md

The frames are a synthetic dive's ground truth at 608x352 (pinhole): RGB, z-depth in metres, true
poses — so both volumes fuse exactly the same input. Each engine runs in its own process (so its
peak memory is its own); time is the median per integrated frame, memory the growth of the peak
resident set while integrating. Needs open3d==0.19.0 (0.20.0's ScalableTSDFVolume integrates
nothing) and Debian's libusb-1.0-0.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import median, peak_rss_mb, peer_env, reset_peak_rss, rss_mb, write_section


def make_frames(folder: Path, frames: int, seed: int = 21) -> Path:
    """Render a pinhole dive at 608x352 with GT for every 3rd frame, save the GT frames as npz."""
    from reeffield.evaluate import gt_frames
    from reeffield.synth import DiveSpec, write_dive

    dive = folder / "dive"
    write_dive(DiveSpec(seed=seed, width=608, height=352, duration_s=frames * 3 / 30.0 + 0.1, gt_every=3,
                        lens="pinhole", fish_per_10m=0.0), dive)
    rgb, depth, poses = [], [], []
    for r, d, _lab, T, _t, cam in gt_frames(dive, (608, 352)):
        rgb.append(r)
        depth.append(d)
        poses.append(T)
    out = folder / "frames.npz"
    np.savez(out, rgb=np.stack(rgb)[:frames], depth=np.stack(depth)[:frames], poses=np.stack(poses)[:frames], K=cam.K)
    return out


def run_reeffield(npz: str, voxel: float) -> dict:
    from reeffield.tsdf import TsdfVolume

    z = np.load(npz)
    vol = TsdfVolume(voxel)
    ones = np.ones(z["depth"].shape[1:], np.float32)
    labels = np.full(ones.shape, 5, np.uint8)
    # compile outside the timing, on a throwaway volume
    TsdfVolume(voxel).integrate(z["depth"][0], z["rgb"][0], labels, ones, 0 * ones, z["K"], z["poses"][0])
    reset_peak_rss()
    base = rss_mb()
    times = []
    for d, c, T in zip(z["depth"], z["rgb"], z["poses"]):
        valid = (d > 0) & (d < 8.0)
        t = time.perf_counter()
        vol.integrate(d, c, labels, ones, 0 * ones, z["K"], T, valid)
        times.append(time.perf_counter() - t)
    t = time.perf_counter()
    pts = vol.extract()
    extract_s = time.perf_counter() - t
    np.save(npz + f".reeffield.{voxel}.npy", pts.xyz)
    return {"ms_per_frame": 1e3 * median(times), "peak_mb": peak_rss_mb() - base, "points": len(pts),
            "extract_s": extract_s, "volume_mb": vol.nbytes / 2 ** 20}


def run_open3d(npz: str, voxel: float) -> dict:
    import open3d as o3d

    z = np.load(npz)
    H, W = z["depth"].shape[1:]
    K = z["K"]
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=4 * voxel, color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    reset_peak_rss()
    base = rss_mb()
    times = []
    for d, c, T in zip(z["depth"], z["rgb"], z["poses"]):
        d = np.where((d > 0) & (d < 8.0), d, 0).astype(np.float32)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(c)), o3d.geometry.Image(d), depth_scale=1.0, depth_trunc=8.0,
            convert_rgb_to_intensity=False)
        t = time.perf_counter()
        vol.integrate(rgbd, intr, np.linalg.inv(T))
        times.append(time.perf_counter() - t)
    t = time.perf_counter()
    pcd = vol.extract_point_cloud()
    extract_s = time.perf_counter() - t
    xyz = np.asarray(pcd.points)
    np.save(npz + f".open3d.{voxel}.npy", xyz)
    return {"ms_per_frame": 1e3 * median(times), "peak_mb": peak_rss_mb() - base, "points": len(xyz),
            "extract_s": extract_s}


def _child(engine: str, npz: str, voxel: float) -> dict:
    # each engine in the environment it would run in on its own: Open3D without reeffield's OpenMP wait policy
    env = peer_env() if engine == "open3d" else None
    out = subprocess.run([sys.executable, "-m", "bench.tsdf_bench", "--child", engine, npz, str(voxel)],
                         check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Median nearest-neighbour distance between the two clouds (both ways, mean)."""
    from scipy.spatial import cKDTree

    da = cKDTree(b).query(a)[0]
    db = cKDTree(a).query(b)[0]
    return float((np.median(da) + np.median(db)) / 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--child", nargs=3, metavar=("ENGINE", "NPZ", "VOXEL"))
    args = ap.parse_args()
    if args.child:
        engine, npz, voxel = args.child
        res = (run_reeffield if engine == "reeffield" else run_open3d)(npz, float(voxel))
        print(json.dumps(res))
        return
    with tempfile.TemporaryDirectory() as tmp:
        npz = str(make_frames(Path(tmp), args.frames))
        rows = []
        for voxel in (0.01, 0.02):
            runs = {"reeffield": [], "open3d": []}
            for _ in range(args.repeat):  # interleaved, so machine noise hits both
                for engine in runs:
                    runs[engine].append(_child(engine, npz, voxel))
            ours = {k: median([r[k] for r in runs["reeffield"]]) for k in ("ms_per_frame", "peak_mb", "points")}
            peer = {k: median([r[k] for r in runs["open3d"]]) for k in ("ms_per_frame", "peak_mb", "points")}
            dist = chamfer(np.load(npz + f".reeffield.{voxel}.npy"), np.load(npz + f".open3d.{voxel}.npy"))
            rows.append((voxel, ours, peer, dist))
    lines = ["| voxel | reeffield ms/frame | Open3D ms/frame | speed-up | reeffield peak MB | Open3D peak MB | "
             "memory ratio | points (ours / Open3D) | surfaces apart (median) |", "|---|---|---|---|---|---|---|---|---|"]
    for voxel, o, p, d in rows:
        lines.append(f"| {100 * voxel:.0f} cm | {o['ms_per_frame']:.1f} | {p['ms_per_frame']:.1f} | "
                     f"**{p['ms_per_frame'] / o['ms_per_frame']:.1f}x** | {o['peak_mb']:.0f} | {p['peak_mb']:.0f} | "
                     f"**{o['peak_mb'] / max(p['peak_mb'], 1e-9):.2f}** | {o['points']:,} / {p['points']:,} | {1000 * d:.1f} mm |")
    body = (f"{args.frames} frames of a synthetic dive (608x352, GT depth and poses, depth < 8 m), integrated by "
            f"each engine in its own process; medians of {args.repeat} interleaved runs. Speed-up = Open3D time / "
            "reeffield time; memory ratio = reeffield / Open3D growth of peak RSS while integrating "
            "(goal at 1 cm: >= 3x faster, <= 1/3 of the memory).\n\n" + "\n".join(lines))
    write_section("tsdf", "TSDF fusion vs Open3D ScalableTSDFVolume", "python -m bench.tsdf_bench", body)


if __name__ == "__main__":
    main()
