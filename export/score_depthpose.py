"""Score depth-pose checkpoints on synthetic dives with GT, as training's validation does.

    python -m export.score_depthpose models/torch/depthpose.pt runs/dp/best.pt --dives data/synth/val_camera/*

Prints one JSON line per checkpoint: metric AbsRel and delta<1.25, AbsRel of each frame's depth
scaled to GT (the depth's shape), and the relative pose translation error, over windows spread
evenly across all the dives (export.train_depthpose.spread_windows).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from .data import WindowDataset, load_synth_dive
from .onnx_export import load_checkpoint
from .train_depthpose import VAL_BATCHES, evaluate, spread_windows
from .training import parse_size


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--dives", nargs="+", required=True, help="reeffield synth folders (with GT)")
    ap.add_argument("--size", default="320x192")
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--cache", type=Path, default=Path("data/cache"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    size = parse_size(args.size)
    windows = WindowDataset([load_synth_dive(Path(d), size, args.cache) for d in args.dives], args.window,
                            augment=False)
    loader = DataLoader(spread_windows(windows, VAL_BATCHES * args.batch), batch_size=args.batch, shuffle=False)
    for path in args.checkpoints:
        print(json.dumps({"checkpoint": str(path), **evaluate(load_checkpoint("depthpose", path)[0], loader)}), flush=True)


if __name__ == "__main__":
    main()
