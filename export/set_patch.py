"""Change a segment graph's source patch (``reeffield.patch``) without touching the network.

    python -m export.set_patch models/segment.onnx --patch 5312x2988 --manifest models/manifest.json --name segment

The patch says how much of a frame one network input shows, in pixels of the full frame; the runtime
shrinks it, keeping its aspect, to fit a smaller frame (reeffield.segment.fit_patch). The shipped net
was trained on whole 1280x720 frames (HERO10 Linear, 16:9), so its patch is the largest 16:9 frame a
GoPro records (5.3K, 5312x2988): every 16:9 video is segmented whole, as at training, whatever its
resolution, and a 4:3 or 8:7 one in full-width 16:9 bands. It had been exported with 1920x1080, which
is the same at 720p and 1080p but cut a 4K frame into 3 x 3 tiles of a quarter of the view each: nine
times the network calls, and colonies twice the size the net was trained on (docs/decisions.md,
"Twelfth session").

Only the metadata changes: the graph's nodes and weights are written back as they were read, so the
network gives the same numbers bit for bit (checked here on a random input before the file is
replaced). The manifest entry's contract, sha256 and size follow, and the command is recorded in it.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

import numpy as np

from .onnx_export import set_metadata


def _probs(path: Path, x: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(["probs"], {"image": x})[0]


def set_patch(path: Path, patch: tuple[int, int]) -> dict:
    """Rewrite ``path`` with ``reeffield.patch`` = patch; returns the new metadata."""
    import onnx

    model = onnx.load(str(path))
    meta = {p.key: json.loads(p.value) for p in model.metadata_props}
    if meta.get("reeffield.kind") != "segment":
        sys.exit(f"error: {path} is not a segment graph (reeffield.kind = {meta.get('reeffield.kind')!r})")
    meta["reeffield.patch"] = [int(patch[0]), int(patch[1])]
    W, H = meta["reeffield.input_size"]
    x = np.random.default_rng(0).integers(0, 255, (1, H, W, 3), dtype=np.uint8)
    before = _probs(path, x)
    tmp = path.with_suffix(".tmp.onnx")
    shutil.copyfile(path, tmp)
    set_metadata(tmp, meta)
    if not np.array_equal(_probs(tmp, x), before):
        tmp.unlink()
        sys.exit("error: the rewritten graph does not give the same probabilities; nothing was changed")
    tmp.replace(path)
    return meta


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("--patch", required=True, help="W x H in pixels of the full frame, e.g. 5312x2988")
    ap.add_argument("--manifest", type=Path, default=None)
    ap.add_argument("--name", default=None, help="manifest key (default: the file stem)")
    args = ap.parse_args(argv)
    pw, ph = (int(v) for v in args.patch.lower().split("x"))
    meta = set_patch(args.model, (pw, ph))
    print(f"{args.model}: reeffield.patch = {meta['reeffield.patch']}")
    if args.manifest:
        from reeffield.models import sha256

        data = json.loads(args.manifest.read_text())
        entry = data["models"][args.name or args.model.stem]
        entry["contract"] = meta
        entry["sha256"] = sha256(args.model)
        entry["bytes"] = args.model.stat().st_size
        entry["metadata_command"] = "python -m export.set_patch " + " ".join(
            shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
        args.manifest.write_text(json.dumps(data, indent=2) + "\n")


if __name__ == "__main__":
    main()
