"""Render the synthetic dives the shipped models are trained and validated on.

    python -m export.make_dataset --out data/synth            # 16 training + 4 validation dives
    python -m export.make_dataset --out data/synth --camera-val   # 12 validation dives as a camera records
    python -m export.make_dataset --out data/synth --test     # the 3 held-out test dives
    python -m export.make_dataset --out data/synth --camera-train # 8 training dives as a camera records
    python -m export.make_dataset --out data/synth --test-oblique # 2 held-out dives filmed 10-20 degrees down
    python -m export.make_dataset --out data/synth --camera-check # 6 more camera-like validation dives
    python -m export.make_dataset --out data/synth --camera-train2 # 16 more camera-like training dives

Each dive is one `reeffield synth` call with parameters drawn from its seed (altitude, pitch,
turbidity, speed, fish), pinhole lens (the runtime feeds the networks rectified frames), ground
truth every 3rd frame (10 fps at 30 fps); the camera-like dives (--camera-val, --camera-train, --test)
are recorded at 1280x720 through the HERO10 housing lens, as the runtime sees a GoPro. Seeds: training
1000+, validation 2000+; evaluation and benchmarks use seeds below 1000 or from 3000 on, which no model
has seen.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

TRAIN_SEEDS = range(1000, 1016)
VAL_SEEDS = range(2000, 2004)
TEST_SEEDS = range(3001, 3004)  # held out: the accuracy reported in the manifest and README
# validation dives recorded like the test ones (1280x720, HERO10 housing lens, rectified by the
# runtime): the pinhole validation dives show objects larger than the wider HERO10 lens does, so
# choices about the deployed model (input size, which fine-tune) are made on these instead.
# 2106-2111 were added on 2026-12-17 (fifth session) because six dives could not tell settings
# apart that differ by less than their dive-to-dive noise (docs/decisions.md)
CAMERA_VAL_SEEDS = range(2100, 2112)
# six more drawn the same way, rendered on 2026-12-17 (seventh session) and kept out of every choice
# made before: a fresh check for a candidate chosen by looking at 2100-2111 (docs/decisions.md)
CAMERA_CHECK_SEEDS = range(2112, 2118)
# training dives recorded like the camera too (HERO10 lens, 1280x720), so the segmentation net sees
# objects at the size the deployed lens shows them; rendered at 10 fps with GT on every frame (the
# same 10 labelled frames a second as the 30 fps dives, a third of the rendering)
CAMERA_TRAIN_SEEDS = range(1100, 1108)
# sixteen more drawn the same way, rendered on 2026-12-18 (ninth session) for a segmentation fine-tune
# on three times the camera-like frames (docs/decisions.md, "Ninth session"); a folder of their own so
# that the shipped net's recorded command (train_camera/*) keeps meaning the eight it was trained on
CAMERA_TRAIN2_SEEDS = range(1108, 1124)
# held-out dives filmed obliquely (10-20 degrees below the horizon, where `reeffield map` warns that
# cover is biased): the test dives above were all drawn steeper than 28 degrees
TEST_OBLIQUE_SEEDS = range(3004, 3006)
OBLIQUE_PITCH = (-20.0, -10.0)
PITCH = (-40.0, -10.0)  # every other set's draw
# the pinhole training and validation dives' defaults (their flags can change them)
TRAIN_DURATION, VAL_DURATION, PINHOLE_SIZE = 40.0, 20.0, "512x288"


def dive_args(seed: int, duration: float, size: str, lens: str = "pinhole", fps: float = 30.0,
              pitch: tuple[float, float] = PITCH) -> list[str]:
    rng = np.random.default_rng([seed, 42])
    # GT at 10 frames a second whatever the frame rate (30 fps is synth's default, left implicit)
    fps_arg = [] if fps == 30.0 else ["--fps", f"{fps:g}"]
    return ["--seed", str(seed), "--size", size, "--duration", f"{duration:g}", "--lens", lens, *fps_arg,
            "--gt-every", str(max(1, round(fps / 10))), "--altitude", f"{rng.uniform(1.2, 4.0):.2f}",
            "--pitch", f"{rng.uniform(*pitch):.1f}", "--turbidity", f"{rng.uniform(0.5, 1.8):.2f}", "--speed", f"{rng.uniform(0.25, 0.5):.2f}",
            "--fish", f"{rng.uniform(2, 8):.1f}"]


# each set a flag renders: (folder, seeds, seconds, size, lens, fps, pitch range), all recorded like a GoPro
CAMERA_SETS = {
    "test": ("test", TEST_SEEDS, 20.0, "1280x720", "hero10", 30.0, PITCH),
    "test_oblique": ("test_oblique", TEST_OBLIQUE_SEEDS, 20.0, "1280x720", "hero10", 30.0, OBLIQUE_PITCH),
    "camera_val": ("val_camera", CAMERA_VAL_SEEDS, 12.0, "1280x720", "hero10", 30.0, PITCH),
    "camera_check": ("val_check", CAMERA_CHECK_SEEDS, 12.0, "1280x720", "hero10", 30.0, PITCH),
    "camera_train": ("train_camera", CAMERA_TRAIN_SEEDS, 30.0, "1280x720", "hero10", 10.0, PITCH),
    "camera_train2": ("train_camera2", CAMERA_TRAIN2_SEEDS, 30.0, "1280x720", "hero10", 10.0, PITCH),
}


def dive_plan(flag: str | None, n_train: int = len(TRAIN_SEEDS), train_duration: float = TRAIN_DURATION,
              val_duration: float = VAL_DURATION, size: str = PINHOLE_SIZE) -> list[tuple]:
    """The dives one make_dataset call renders, as (folder, seed, seconds, size, lens, fps, pitch
    range): the set of a flag of CAMERA_SETS, or (None) the pinhole training and validation dives."""
    if flag is not None:
        split, seeds, *recording = CAMERA_SETS[flag]
        return [(split, s, *recording) for s in seeds]
    return ([("train", s, train_duration, size, "pinhole", 30.0, PITCH) for s in list(TRAIN_SEEDS)[:n_train]]
            + [("val", s, val_duration, size, "pinhole", 30.0, PITCH) for s in VAL_SEEDS])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("data/synth"))
    ap.add_argument("--size", default=PINHOLE_SIZE)
    ap.add_argument("--train-duration", type=float, default=TRAIN_DURATION)
    ap.add_argument("--val-duration", type=float, default=VAL_DURATION)
    ap.add_argument("--n-train", type=int, default=len(TRAIN_SEEDS))
    ap.add_argument("--test", action="store_true", help="render the held-out test dives instead (1280x720, "
                                                        "HERO10 housing lens, as a camera would record them)")
    ap.add_argument("--camera-val", action="store_true", help="render the validation dives recorded like the test "
                                                              "ones (seeds 2100-2111, 12 s, 1280x720, HERO10 lens)")
    ap.add_argument("--camera-check", action="store_true", help="render six more validation dives recorded like "
                    "the test ones (2112-2117, data/synth/val_check), for a candidate chosen on the others")
    ap.add_argument("--camera-train", action="store_true", help="render training dives recorded like the test ones "
                                                                "(seeds 1100-1107, 30 s at 10 fps, 1280x720, HERO10 lens)")
    ap.add_argument("--camera-train2", action="store_true", help="render sixteen more training dives recorded "
                    "like the test ones (seeds 1108-1123, data/synth/train_camera2)")
    ap.add_argument("--test-oblique", action="store_true", help="render the held-out dives filmed obliquely "
                                                                "(seeds 3004-3005, 10-20 degrees down, 1280x720, HERO10 lens)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    chosen = [flag for flag in CAMERA_SETS if getattr(args, flag)]
    if len(chosen) > 1:
        ap.error("give one of " + ", ".join("--" + f.replace("_", "-") for f in CAMERA_SETS) + " at a time")
    flag = chosen[0] if chosen else None
    plan = dive_plan(flag, args.n_train, args.train_duration, args.val_duration, args.size)
    commands = []
    for split, seed, duration, size, lens, fps, pitch in plan:
        out = args.out / split / f"dive{seed}"
        cmd = [sys.executable, "-m", "reeffield.cli", "synth", "--out", str(out),
               *dive_args(seed, duration, size, lens, fps, pitch)]
        commands.append(" ".join(["reeffield", *cmd[3:]]))
        if (out / "scene.json").exists():
            continue
        print(commands[-1], flush=True)
        subprocess.run(cmd, check=True)
    # the commands of each set, as rendered (commands_camera_train.json for --camera-train, ...)
    (args.out / (f"commands_{flag}.json" if flag else "commands.json")).write_text(json.dumps(commands, indent=2))


if __name__ == "__main__":
    main()
