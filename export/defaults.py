"""The exact commands behind the shipped default models (models/), in one place.

    python -m export.defaults data      # render the synthetic training, validation and test dives
    python -m export.defaults train     # train both networks (concurrently, one thread each), then
                                        # fine-tune the segmentation net (zoom-out crops, 2 threads)
    python -m export.defaults ship      # export to ONNX (parity, int8 check), manifest, accuracy

Each training command is recorded verbatim in models/manifest.json.
"""

from __future__ import annotations

import glob
import shlex
import subprocess
import sys

TRAIN = "data/synth/train/*"
VAL = "data/synth/val/*"

DEPTHPOSE = ("python -m export.train_depthpose --dives {train} --val {val} --out runs/depthpose --window 5 "
             "--size 320x192 --backbone light --batch 4 --lr 5e-4 --steps 1500 --sup-depth 1 --sup-pose 10 "
             "--threads 1 --save-every 250")
SEGMENT = ("python -m export.train_segment --dives {train} --val {val} --out runs/segment --size 384x224 "
           "--backbone light --batch 8 --lr 1e-3 --steps 4000 --balance 0.5 --threads 1 --save-every 500")
# stage 2 of the segmentation net: from stage 1's weights, with crops that also zoom out (objects
# smaller than the training videos show them: the HERO10 lens is wider than their pinhole), exported
# at 512x288 (more pixels than its 384x224 crops; the U-Net is fully convolutional). Six of the
# twelve training dives, no validation split: best.pt is the last step (time-boxed on 2 cores).
SEGMENT_FT = ("python -m export.train_segment --dives " + " ".join(f"data/synth/train/dive{s}" for s in range(1000, 1006))
              + " --out runs/segment_ft --init runs/segment/best.pt --size 384x224 --backbone light --batch 8 "
              "--lr 3e-4 --steps 900 --minutes 58 --balance 0.5 --threads 2 --save-every 100")
EXPORT_DEPTHPOSE = ("python -m export.onnx_export depthpose runs/depthpose/best.pt --out models/depthpose.onnx "
                    "--calib data/synth/val/dive2000 data/synth/val/dive2001 --int8 --manifest models/manifest.json "
                    "--name depthpose")
EXPORT_SEGMENT = ("python -m export.onnx_export segment runs/segment_ft/best.pt --out models/segment.onnx "
                  "--size 512x288 --patch 1920x1080 --overlap 0.1 --calib data/synth/val/dive2000 data/synth/val/dive2001 --int8 "
                  "--manifest models/manifest.json --name segment")


def shown(cmd: str) -> str:
    return cmd.format(train=TRAIN, val=VAL)


def argv(cmd: str) -> list[str]:
    parts = shlex.split(shown(cmd))
    out = [sys.executable if parts[0] == "python" else parts[0]]
    for p in parts[1:]:
        out += sorted(glob.glob(p)) if "*" in p else [p]
    return out


def main() -> None:
    what = sys.argv[1] if len(sys.argv) > 1 else ""
    if what == "data":
        subprocess.run([sys.executable, "-m", "export.make_dataset", "--out", "data/synth", "--n-train", "12"], check=True)
        subprocess.run([sys.executable, "-m", "export.make_dataset", "--out", "data/synth", "--test"], check=True)
    elif what == "train":
        procs = [subprocess.Popen(argv(c)) for c in (DEPTHPOSE, SEGMENT)]
        if any(p.wait() for p in procs):
            sys.exit("training failed")
        subprocess.run(argv(SEGMENT_FT), check=True)
    elif what == "ship":
        subprocess.run(argv(EXPORT_DEPTHPOSE) + ["--command", shown(DEPTHPOSE)], check=True)
        subprocess.run(argv(EXPORT_SEGMENT) + ["--command", shown(SEGMENT) + " && " + shown(SEGMENT_FT)], check=True)
        subprocess.run([sys.executable, "-c", _SAVE_TORCH], check=True)
        subprocess.run([sys.executable, "-m", "export.accuracy", "--dives", *sorted(glob.glob("data/synth/test/*"))],
                       check=True)
    else:
        sys.exit(__doc__)


# the torch weights the ONNX graphs came from (for bench/models_bench.py and re-export)
# (the segment net's meta says the graph's input size, so torch is timed on the same input)
_SAVE_TORCH = """
import json, pathlib, torch
pathlib.Path("models/torch").mkdir(exist_ok=True)
manifest = json.loads(pathlib.Path("models/manifest.json").read_text())["models"]
for name, run in (("depthpose", "depthpose"), ("segment", "segment_ft")):
    s = torch.load(f"runs/{run}/best.pt", map_location="cpu", weights_only=False)
    meta = dict(s["meta"])
    size = manifest[name]["contract"]["reeffield.input_size"]
    if list(meta["size"]) != list(size):
        meta["training_size"], meta["size"] = meta["size"], list(size)
    torch.save({"model": s["model"], "meta": meta, "step": s["step"], "val": s.get("val", {})},
               f"models/torch/{name}.pt")
"""

if __name__ == "__main__":
    main()
