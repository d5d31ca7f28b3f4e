#!/usr/bin/env bash
# Export the trained defaults (runs/ from export/train_defaults.sh) into models/, check them, and
# measure their accuracy on held-out dives. The exact commands behind models/manifest.json.
set -euo pipefail
python -m export.onnx_export depthpose runs/depthpose/best.pt --out models/depthpose.onnx \
    --calib data/synth/val/dive2000 data/synth/val/dive2001 --int8 --manifest models/manifest.json --name depthpose \
    --command "$(grep -v '^#' export/train_defaults.sh | tr '\n' ' ' | sed 's/.*\(python -m export.train_depthpose[^&]*\)&.*/\1/')"
python -m export.onnx_export segment runs/segment/best.pt --out models/segment.onnx --patch 1920x1080 --overlap 0.1 \
    --calib data/synth/val/dive2000 data/synth/val/dive2001 --int8 --manifest models/manifest.json --name segment \
    --command "$(grep -v '^#' export/train_defaults.sh | tr '\n' ' ' | sed 's/.*\(python -m export.train_segment[^&]*\)&.*/\1/')"
mkdir -p models/torch
python - <<'PY'
import torch
for name in ("depthpose", "segment"):
    state = torch.load(f"runs/{name}/best.pt", map_location="cpu", weights_only=False)
    torch.save({"model": state["model"], "meta": state["meta"], "step": state["step"], "val": state.get("val", {})},
               f"models/torch/{name}.pt")
PY
python -m export.make_dataset --out data/synth --test
python -m export.accuracy --dives data/synth/test/*
