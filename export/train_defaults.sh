#!/usr/bin/env bash
# The exact commands that produced the shipped default models (models/), in order.
# Data: 12 training + 4 validation synthetic dives (seeds 1000-1011, 2000-2003).
set -euo pipefail
python -m export.make_dataset --out data/synth --n-train 12
python -m export.train_depthpose --dives data/synth/train/* --val data/synth/val/* --out runs/depthpose \
    --window 5 --size 320x192 --backbone light --batch 4 --lr 5e-4 --steps 1500 --sup-depth 1 --sup-pose 10 \
    --threads 1 --save-every 250 &
python -m export.train_segment --dives data/synth/train/* --val data/synth/val/* --out runs/segment \
    --size 384x224 --backbone light --batch 8 --lr 1e-3 --steps 4000 --threads 1 --save-every 500 &
wait
