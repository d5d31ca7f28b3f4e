"""The exact commands behind the shipped default models (models/), in one place.

    python -m export.defaults data      # render the synthetic training, validation and test dives
    python -m export.defaults train     # train both networks (concurrently, one thread each), then
                                        # fine-tune the segmentation net on camera-like dives, then
                                        # self-train it on the real clip (three rounds: T18,
                                        # then T18 trained on: T21)
    python -m export.defaults ship      # export to ONNX (parity, int8 check), manifest, accuracy
    python -m export.defaults tried [transfer|transfer-t2|imagenorm-t5|cam|cam3|grad|seg2|more|more2|
                                     selftrain-t9|...|selftrain-t21]  # rerun one tried
                                        # (depth-pose 2026-12-17 and -18, segmentation 2026-12-18 on):
                                        # trains (resumes from its last.pt), then exports; seg2, more and
                                        # more2 first render the sixteen dives they add

Each training command is recorded verbatim in models/manifest.json.
"""

from __future__ import annotations

import glob
import shlex
import subprocess
import sys

TRAIN = "data/synth/train/*"
VAL = "data/synth/val/*"
# the fine-tune's data: six pinhole training dives and the eight recorded like the camera (HERO10
# lens, rectified), about as many labelled frames of each; chosen on the camera-like validation dives
TRAIN_FT = " ".join([*(f"data/synth/train/dive{s}" for s in range(1000, 1006)), "data/synth/train_camera/*"])
# the two camera-like validation dives the shipped segmentation net was chosen on (the manifest's
# `val_camera/*` held only these then; make_dataset --camera-val now renders 2100-2111)
VAL_FT = "data/synth/val_camera/dive2100 data/synth/val_camera/dive2101"

DEPTHPOSE = ("python -m export.train_depthpose --dives {train} --val {val} --out runs/depthpose --window 5 "
             "--size 320x192 --backbone light --batch 4 --lr 5e-4 --steps 1500 --sup-depth 1 --sup-pose 10 "
             "--threads 1 --save-every 250")
SEGMENT = ("python -m export.train_segment --dives {train} --val {val} --out runs/segment --size 384x224 "
           "--backbone light --batch 8 --lr 1e-3 --steps 4000 --balance 0.5 --threads 1 --save-every 500")
SEGMENT_FT = ("python -m export.train_segment --dives {train_ft} --val {val_ft} --out runs/segment_cam "
              "--size 384x224 --backbone light --batch 8 --lr 5e-4 --steps 3000 --balance 0.5 --threads 2 "
              "--save-every 250 --init runs/segment/best.pt --minutes 80")
# the transfer candidates of 2026-12-22 (docs/decisions.md, "Thirteenth session"), tried and not shipped: an
# ImageNet MobileNetV2 encoder (Google's quantised TFLite, dequantised; lower half frozen) and a light decoder,
# trained on the eight camera-like dives with the real clip's frames as unlabelled style (Fourier domain
# adaptation) and underwater photometric augmentation; T2 adds two rounds of confident pseudo-labels on the real
# frames. On the real clip's report frames T1 reads 75.4% of points right as sand or hard (the shipped net
# 59.8%), on synthetic test dive 3001 83.3% / 65.9% pixel / mean class (the shipped net 89.0% / 82.5%)
TFLITE = "../shared/data/pretrained/mobilenet_v2_1.0_224_quant.tflite"
REAL_STYLE = "../shared/data/reef/demo_input.mp4"
SEGMENT_TRANSFER_T1_TRIED = (
    "python -m export.train_transfer --dives data/synth/train_camera/dive1100 data/synth/train_camera/dive1101 "
    "data/synth/train_camera/dive1102 data/synth/train_camera/dive1103 data/synth/train_camera/dive1104 "
    "data/synth/train_camera/dive1105 data/synth/train_camera/dive1106 data/synth/train_camera/dive1107 "
    f"--real {REAL_STYLE} --tflite {TFLITE} --samples 3000 --steps 1200 --batch 12 --threads 1 --out runs/seg_t1")
SEGMENT_TRANSFER_T2_TRIED = SEGMENT_TRANSFER_T1_TRIED.replace("--out runs/seg_t1", "--pseudo-rounds 2 --out runs/seg_t2")
EXPORT_TRANSFER_TRIED = ("python -m export.onnx_export segment runs/seg_t1/best.pt --out runs/seg_t1/cand.onnx "
                         "--patch 5312x2988 --overlap 0.1")
# a depth-pose fine-tune on the camera-like dives, tried and not shipped (docs/decisions.md, "Tried again on
# 2026-12-17"): its cover on the validation dives was worse (python -m export.defaults tried cam)
DEPTHPOSE_CAM_TRIED = ("python -m export.train_depthpose --init models/torch/depthpose.pt --dives {train_ft} "
                       "--val data/synth/val_camera/* --out runs/depthpose_cam --window 5 --size 320x192 "
                       "--backbone light --batch 4 --lr 2e-4 --steps 2000 --minutes 50 --sup-depth 1 --sup-pose 10 "
                       "--threads 2 --save-every 100")
# the same fine-tune 480 steps to its learning-rate floor, best.pt ranked by the depth's shape on all twelve
# camera-like validation dives (docs/decisions.md, "Sixth session"): the depth better (scaled AbsRel 0.093 ->
# 0.072), the cover not (2101 5.0 -> 8.7 points)
DEPTHPOSE_CAM3_TRIED = ("python -m export.train_depthpose --init models/torch/depthpose.pt --dives {train_ft} "
                        "--val data/synth/val_camera/* --out runs/depthpose_cam3 --window 5 --size 320x192 "
                        "--backbone light --batch 4 --lr 2e-4 --steps 480 --minutes 75 --sup-depth 1 --sup-pose 10 "
                        "--threads 2 --save-every 80 --rank-by absrel_scaled")
EXPORT_CAM3_TRIED = ("python -m export.onnx_export depthpose runs/depthpose_cam3/best.pt "
                     "--out runs/depthpose_cam3/cand.onnx --calib data/synth/val/dive2000")
# the same from the shipped net with the gradient matching of the log-depth residual added (sharper depth
# steps at colony edges, which the fusion otherwise smears along the ray), 1100 steps (docs/decisions.md,
# "Seventh session"): the depth better still (scaled AbsRel 0.093 -> 0.061), the cover not (2101 5.0 -> 11.0)
DEPTHPOSE_GRAD_TRIED = ("python -m export.train_depthpose --init models/torch/depthpose.pt --dives {train_ft} "
                        "--val data/synth/val_camera/* --out runs/depthpose_grad --window 5 --size 320x192 "
                        "--backbone light --batch 4 --lr 2e-4 --steps 1100 --minutes 82 --sup-depth 1 --sup-grad 2 "
                        "--sup-pose 10 --threads 2 --save-every 100 --rank-by absrel_scaled")
EXPORT_GRAD_TRIED = ("python -m export.onnx_export depthpose runs/depthpose_grad/best.pt "
                     "--out runs/depthpose_grad/cand.onnx --calib data/synth/val/dive2000")
# a segmentation fine-tune from the shipped net on sixteen more camera-like dives (make_dataset --camera-train2),
# 2000 steps (docs/decisions.md, "Ninth session"): better segmentation (test 90.6% / 85.5% -> 91.4% / 87.0%,
# flip-averaged), cover a little better on average (validation 3.81 -> 3.67), short of the 0.3 its rule asked
RENDER_CAM2_TRIED = "python -m export.make_dataset --out data/synth --camera-train2"
SEGMENT_CAM2_TRIED = ("python -m export.train_segment --init models/torch/segment_synthetic.pt --dives "
                      "data/synth/train/dive1000 data/synth/train/dive1001 data/synth/train/dive1002 "
                      "data/synth/train/dive1003 data/synth/train/dive1004 data/synth/train/dive1005 "
                      "data/synth/train_camera/* data/synth/train_camera2/* --val {val_ft} --out runs/segment_cam2 "
                      "--size 384x224 --backbone light --batch 8 --lr 2e-4 --steps 2000 --balance 0.5 --threads 2 "
                      "--save-every 250 --minutes 60")
EXPORT_SEG_CAM2_TRIED = ("python -m export.onnx_export segment runs/segment_cam2/best.pt "
                         "--out runs/segment_cam2/cand.onnx --patch 1920x1080 --overlap 0.1 "
                         "--calib data/synth/val/dive2000 data/synth/val/dive2001")
# the gradient-matching fine-tune again on all thirty training dives (the sixteen of seg2 added), 600 steps
# (docs/decisions.md, "Tenth session", item 3): the best depth yet (scaled AbsRel 0.093 -> 0.059) and 2108
# 7.0 -> 3.5, 2111 7.4 -> 5.4 points, but 2104, 2106, 2107 worse by 1.0-1.8 (python -m export.defaults tried more)
DEPTHPOSE_MORE_TRIED = ("python -m export.train_depthpose --init models/torch/depthpose.pt --dives {train_ft} "
                        "data/synth/train_camera2/* --val data/synth/val_camera/* --out runs/depthpose_more --window 5 "
                        "--size 320x192 --backbone light --batch 4 --lr 2e-4 --steps 600 --minutes 55 --sup-depth 1 "
                        "--sup-grad 2 --sup-pose 10 --threads 2 --save-every 100 --rank-by absrel_scaled")
EXPORT_MORE_TRIED = ("python -m export.onnx_export depthpose runs/depthpose_more/best.pt "
                     "--out runs/depthpose_more/cand.onnx --calib data/synth/val/dive2000")
# the same continued from that run's best.pt at half its learning rate, 600 steps (docs/decisions.md, "Eleventh
# session", item 5): validation scaled AbsRel 0.059 -> 0.056, flat after step 200; lab.experiments.depth_blend's
# oracle (true poses) 18 of 23 dives within 5 points, mean 3.37, against the 21 and 2.72 its rule asked
# (python -m export.defaults tried more2)
DEPTHPOSE_MORE2_TRIED = ("python -m export.train_depthpose --init runs/depthpose_more/best.pt --dives {train_ft} "
                         "data/synth/train_camera2/* --val data/synth/val_camera/* --out runs/depthpose_more2 "
                         "--window 5 --size 320x192 --backbone light --batch 4 --lr 1e-4 --steps 600 --minutes 40 "
                         "--sup-depth 1 --sup-grad 2 --sup-pose 10 --threads 2 --save-every 100 --rank-by absrel_scaled")
EXPORT_MORE2_TRIED = ("python -m export.onnx_export depthpose runs/depthpose_more2/best.pt "
                      "--out runs/depthpose_more2/cand.onnx --calib data/synth/val/dive2000")
# the shipped net normalising each image by its own statistics, trained through the real clip's colours
# (docs/decisions.md, "Fourteenth session"): real report frames 59.8% -> 84.4% sand vs hard, synthetic dive
# 3001 89.0% / 82.5% -> 80.7% / 73.6%; not shipped. Its AdaBN relatives: python -m lab.experiments.adabn
SEGMENT_IMAGENORM_T5_TRIED = (
    "python -m export.train_segment --init models/torch/segment_synthetic.pt --dives data/synth/train_camera/dive1100 "
    "data/synth/train_camera/dive1101 data/synth/train_camera/dive1102 data/synth/train_camera/dive1103 "
    "data/synth/train_camera/dive1104 data/synth/train_camera/dive1105 data/synth/train_camera/dive1106 "
    f"data/synth/train_camera/dive1107 --real {REAL_STYLE} --out runs/seg_t5 --size 384x224 --backbone light "
    "--batch 8 --lr 4e-4 --steps 600 --balance 0.5 --threads 2 --save-every 100 --norm image")
EXPORT_IMAGENORM_T5_TRIED = ("python -m export.onnx_export segment runs/seg_t5/best.pt --out runs/seg_t5/cand.onnx "
                             "--patch 5312x2988 --overlap 0.1")
# self-training on the real clip (docs/decisions.md, "Eighteenth session"), tried and not shipped. The teacher is
# T8 (the shipped net fine-tuned with real sand's look on colour-standardised dives, seventeenth session) run
# through the clip's rgb colour transfer; its pixels are labelled by class thresholds on its probabilities, on
# the half of the clip nearest the choose frames; the students are the shipped net trained on those beside the
# synthetic dives. Report frames (sand vs hard / sand recall): T9 87.7% / 62.9%, T10 86.1% / 68.6%, T11 and T12
# 86.9% / 65.7%, T13 85.2% / 62.9% against the shipped net's 59.8% / 0%; synthetic mean class 0.6-3.3 points down
# on the test dives
# (python -m export.defaults tried selftrain-t10; t9, t11, t12 and t13 likewise). Every tried command's
# models/torch/segment_synthetic.pt is the file they ran with as models/torch/segment.pt, the net shipped
# until T14 (renamed, the same bytes)
FT_DIVES = " ".join([*(f"data/synth/train/dive{s}" for s in range(1000, 1006)),
                     *(f"data/synth/train_camera/dive{s}" for s in range(1100, 1108))])
SEGMENT_T8_TEACHER_TRIED = (
    f"python -m export.train_segment --init models/torch/segment_synthetic.pt --dives {FT_DIVES} --out runs/seg_t8 "
    "--size 384x224 --backbone light --batch 8 --lr 2e-4 --steps 600 --balance 0.5 --threads 2 --save-every 100 "
    "--sand-look 0.5 --colour-standardise rgb")


def _cand(run: str) -> str:
    """The export of a tried segmentation run's best checkpoint, beside it as cand.onnx."""
    return f"python -m export.onnx_export segment runs/{run}/best.pt --out runs/{run}/cand.onnx"


EXPORT_T8_TEACHER_TRIED = _cand("seg_t8")
# writes runs/colour_t8/segment_rgb_demo_input.mp4.onnx: T8 behind the clip's colour transfer (and scores the
# choose frames)
COLOUR_T8_TEACHER_TRIED = ("python -m lab.experiments.colour_transfer --space rgb --checkpoint runs/seg_t8/best.pt "
                           f"--base runs/seg_t8/cand.onnx --splits choose --reference {FT_DIVES} --out runs/colour_t8")
CHOOSE_HALF = "0-25,57-87,119-149,181-211,243-273"  # the clip's frames nearest a choose frame
PSEUDO_T9_TRIED = ("python -m export.pseudo_label --model runs/colour_t8/segment_rgb_demo_input.mp4.onnx "
                   f"--video {REAL_STYLE} --frames {CHOOSE_HALF} --hard-at 0.5 --nonbenthic-below 1.01 "
                   "--others-at 1.01 --out runs/pseudo/demo.npz")
PSEUDO_T10_TRIED = ("python -m export.pseudo_label --model runs/colour_t8/segment_rgb_demo_input.mp4.onnx "
                    f"--video {REAL_STYLE} --frames {CHOOSE_HALF} --out runs/pseudo/demo_t10.npz")
SEGMENT_T9_TRIED = (
    f"python -m export.train_segment --init models/torch/segment_synthetic.pt --dives {FT_DIVES} --out runs/seg_t9 "
    "--size 384x224 --backbone light --batch 8 --lr 2e-4 --steps 600 --balance 0.5 --threads 2 --save-every 100 "
    "--pseudo runs/pseudo/demo.npz --pseudo-share 0.25")
SEGMENT_T10_TRIED = (SEGMENT_T9_TRIED.replace("runs/seg_t9", "runs/seg_t10").replace("demo.npz", "demo_t10.npz")
                     + " --distil models/torch/segment_synthetic.pt --distil-weight 1")
SEGMENT_T11_TRIED = SEGMENT_T10_TRIED.replace("runs/seg_t10", "runs/seg_t11").replace("share 0.25", "share 0.1")
SEGMENT_T12_TRIED = SEGMENT_T10_TRIED.replace("runs/seg_t10", "runs/seg_t12").replace("--lr 2e-4", "--lr 5e-5")
# the second round: T11 the teacher, thresholds for its calibrated probabilities
PSEUDO_T13_TRIED = (f"python -m export.pseudo_label --model runs/seg_t11/cand.onnx --video {REAL_STYLE} "
                    f"--frames {CHOOSE_HALF} --sand-at 0.5 --not-sand-below 0.05 --out runs/pseudo/demo_t13.npz")
SEGMENT_T13_TRIED = SEGMENT_T11_TRIED.replace("runs/seg_t11", "runs/seg_t13").replace("demo_t10.npz", "demo_t13.npz")
# T14: T11 on an encoder of twice the channels holding the shipped net (export.widen)
WIDEN_T14_TRIED = "python -m export.widen models/torch/segment_synthetic.pt --backbone light2x --out runs/seg_w1/init.pt --force"
SEGMENT_T14_TRIED = (SEGMENT_T11_TRIED.replace("runs/seg_t11", "runs/seg_t14")
                     .replace("--init models/torch/segment_synthetic.pt", "--init runs/seg_w1/init.pt")
                     .replace("--backbone light ", "--backbone light2x "))
# T15: a second round, the shipped T14 (segment, sha256 a1372b51d156) the teacher, T14's student recipe
# (run as `--model segment` while T14 was the shipped net; named here by T14's own export, the same bytes,
# since `segment` has changed since)
PSEUDO_T15_TRIED = (f"python -m export.pseudo_label --model runs/seg_t14/cand.onnx --video {REAL_STYLE} "
                    f"--frames {CHOOSE_HALF} --sand-at 0.2 --not-sand-below 0.03 --out runs/pseudo/demo_t15.npz")
SEGMENT_T15_TRIED = SEGMENT_T14_TRIED.replace("runs/seg_t14", "runs/seg_t15").replace("demo_t10.npz", "demo_t15.npz")
# T16: T15 with twice the distillation weight (a firmer hold on the synthetic net's answers)
SEGMENT_T16_TRIED = (SEGMENT_T15_TRIED.replace("runs/seg_t15", "runs/seg_t16")
                     .replace("--distil-weight 1", "--distil-weight 2"))
# T17: a third round, T15 (not shipped) the teacher, T16's student recipe
PSEUDO_T17_TRIED = (f"python -m export.pseudo_label --model runs/seg_t15/cand.onnx --video {REAL_STYLE} "
                    f"--frames {CHOOSE_HALF} --sand-at 0.1 --not-sand-below 0.01 --out runs/pseudo/demo_t17.npz")
SEGMENT_T17_TRIED = SEGMENT_T16_TRIED.replace("runs/seg_t16", "runs/seg_t17").replace("demo_t15.npz", "demo_t17.npz")
# T18: T17 with each synthetic pixel's distillation weighted by its class's --balance weight
SEGMENT_T18_TRIED = SEGMENT_T17_TRIED.replace("runs/seg_t17", "runs/seg_t18") + " --distil-balance"
# T19: a fourth round, T18 (shipped) the teacher, T18's student recipe
PSEUDO_T19_TRIED = (f"python -m export.pseudo_label --model runs/seg_t18/cand.onnx --video {REAL_STYLE} "
                    f"--frames {CHOOSE_HALF} --sand-at 0.1 --not-sand-below 0.03 --out runs/pseudo/demo_t19.npz")
SEGMENT_T19_TRIED = SEGMENT_T18_TRIED.replace("runs/seg_t18", "runs/seg_t19").replace("demo_t17.npz", "demo_t19.npz")
# T21 (twenty-first session): T18 trained on for as many steps again, from its own weights, on its own labels
SEGMENT_T21_TRIED = (SEGMENT_T18_TRIED.replace("--init runs/seg_w1/init.pt", "--init runs/seg_t18/best.pt")
                     .replace("--out runs/seg_t18", "--out runs/seg_t21") + " --seed 1")
# T22 (twenty-second session): T21 from its own weights, held twice as firmly at half the learning rate
SEGMENT_T22_TRIED = (SEGMENT_T21_TRIED.replace("--init runs/seg_t18/best.pt", "--init runs/seg_t21/best.pt")
                     .replace("--out runs/seg_t21", "--out runs/seg_t22").replace("--lr 2e-4", "--lr 1e-4")
                     .replace("--distil-weight 2", "--distil-weight 4").replace("--seed 1", "--seed 2"))
# T23 (twenty-third session): T22 trained on from its own weights, the same hold and learning rate
SEGMENT_T23_TRIED = (SEGMENT_T22_TRIED.replace("--init runs/seg_t21/best.pt", "--init runs/seg_t22/best.pt")
                     .replace("--out runs/seg_t22", "--out runs/seg_t23").replace("--seed 2", "--seed 3"))
# twenty-third session: nets between the widened synthetic net and T21 in weight space (export.interpolate)
WISE_T21_TRIED = [c for a in (50, 60, 70, 80, 90) for c in (
    f"python -m export.interpolate runs/seg_w1/init.pt runs/seg_t21/best.pt --alpha 0.{a} "
    f"--out runs/seg_wise{a}/best.pt --force", _cand(f"seg_wise{a}"))]
_TEACHER = [SEGMENT_T8_TEACHER_TRIED, EXPORT_T8_TEACHER_TRIED, COLOUR_T8_TEACHER_TRIED]
_T14_CHAIN = [*_TEACHER, PSEUDO_T10_TRIED, WIDEN_T14_TRIED, SEGMENT_T14_TRIED, _cand("seg_t14")]
_T15_CHAIN = [*_T14_CHAIN, PSEUDO_T15_TRIED, SEGMENT_T15_TRIED, _cand("seg_t15")]
_T18_CHAIN = [*_T15_CHAIN, PSEUDO_T17_TRIED, SEGMENT_T18_TRIED, _cand("seg_t18")]
# twenty-fourth session: the shipped depth-pose net with ReLUs in its depth decoder (onnxruntime fuses them into
# the convolutions; ELUs leave its blocked layout), fine-tuned from the shipped weights with its own losses and
# distilled towards itself (docs/decisions.md, "DP-R")
# the six pinhole training dives spelt out: the machine it ran on had those six of the shipped net's twelve
DEPTHPOSE_RELU_TRIED = ("python -m export.train_depthpose --init models/torch/depthpose.pt --dives "
                        + " ".join(f"data/synth/train/dive{s}" for s in range(1000, 1006)) + " --val {val} "
                        "--out runs/dp_relu --window 5 --size 320x192 --backbone light --batch 4 --lr 1e-4 --steps 400 "
                        "--sup-depth 1 --sup-pose 10 --threads 2 --save-every 100 --act relu "
                        "--distil models/torch/depthpose.pt --distil-weight 1")
EXPORT_RELU_TRIED = ("python -m export.onnx_export depthpose runs/dp_relu/best.pt --out runs/dp_relu/cand.onnx "
                     "--calib data/synth/val/dive2000")
# twenty-fourth session: per-class logit offsets on T21, fitted on the twelve camera-like validation dives through
# the installed net as a CPU map runs it (`segment` was T21, sha256 ccbbef2a7ffb), folded into its head's bias
# and exported as T21 was (docs/decisions.md, "Class offsets"): mean class up, pixel accuracy down; not shipped
OFFSETS_T21_TRIED = [
    "python -m export.class_offsets runs/seg_t21/best.pt --graph segment --dives "
    + " ".join(f"data/synth/val_camera/dive{s}" for s in range(2100, 2112)) + " --out runs/seg_t21o/best.pt",
    "python -m export.onnx_export segment runs/seg_t21o/best.pt --out runs/seg_t21o/cand.onnx --patch 5312x2988 "
    "--overlap 0.1 --calib data/synth/val/dive2000 --int8 --calib-real runs/pseudo/demo_t17.npz --calib-frames 16"]
# DP-C: the depth decoder alone (encoders and pose decoder frozen), max(x, -1) for ELU, taught to answer as the
# shipped net on the pinhole and the camera-like training dives (docs/decisions.md, "DP-C")
DEPTHPOSE_CLAMP_TRIED = (f"python -m export.train_depthpose --init models/torch/depthpose.pt --dives {FT_DIVES} "
                         "--val {val} --out runs/dp_clamp --window 5 --size 320x192 --backbone light --batch 4 --lr 1e-4 "
                         "--steps 400 --sup-depth 0 --sup-pose 0 --threads 2 --save-every 100 --act clamp "
                         "--freeze-encoders --distil models/torch/depthpose.pt --distil-weight 5 --rank-by absrel_scaled")
EXPORT_CLAMP_TRIED = EXPORT_RELU_TRIED.replace("dp_relu", "dp_clamp")
TRIED = {"transfer": [SEGMENT_TRANSFER_T1_TRIED, EXPORT_TRANSFER_TRIED], "transfer-t2": [SEGMENT_TRANSFER_T2_TRIED],
         "imagenorm-t5": [SEGMENT_IMAGENORM_T5_TRIED, EXPORT_IMAGENORM_T5_TRIED],
         "cam": [DEPTHPOSE_CAM_TRIED], "cam3": [DEPTHPOSE_CAM3_TRIED, EXPORT_CAM3_TRIED],
         "grad": [DEPTHPOSE_GRAD_TRIED, EXPORT_GRAD_TRIED],
         "seg2": [RENDER_CAM2_TRIED, SEGMENT_CAM2_TRIED, EXPORT_SEG_CAM2_TRIED],
         "more": [RENDER_CAM2_TRIED, DEPTHPOSE_MORE_TRIED, EXPORT_MORE_TRIED],
         # its start is "more"'s best.pt: that run first (each training resumes from its last.pt)
         "more2": [RENDER_CAM2_TRIED, DEPTHPOSE_MORE_TRIED, EXPORT_MORE_TRIED, DEPTHPOSE_MORE2_TRIED,
                   EXPORT_MORE2_TRIED],
         "selftrain-t9": [*_TEACHER, PSEUDO_T9_TRIED, SEGMENT_T9_TRIED,
                          _cand("seg_t9")],
         "selftrain-t10": [*_TEACHER, PSEUDO_T10_TRIED, SEGMENT_T10_TRIED,
                           _cand("seg_t10")],
         "selftrain-t11": [*_TEACHER, PSEUDO_T10_TRIED, SEGMENT_T11_TRIED,
                           _cand("seg_t11")],
         "selftrain-t12": [*_TEACHER, PSEUDO_T10_TRIED, SEGMENT_T12_TRIED,
                           _cand("seg_t12")],
         "selftrain-t13": [*_TEACHER, PSEUDO_T10_TRIED, SEGMENT_T11_TRIED,
                           _cand("seg_t11"),
                           PSEUDO_T13_TRIED, SEGMENT_T13_TRIED,
                           _cand("seg_t13")],
         "selftrain-t14": _T14_CHAIN,
         # each round's teacher is the round before's student: those runs first (each resumes from its last.pt)
         "selftrain-t15": _T15_CHAIN,
         "selftrain-t16": [*_T14_CHAIN, PSEUDO_T15_TRIED, SEGMENT_T16_TRIED, _cand("seg_t16")],
         "selftrain-t17": [*_T15_CHAIN, PSEUDO_T17_TRIED, SEGMENT_T17_TRIED, _cand("seg_t17")],
         "selftrain-t18": _T18_CHAIN,
         "selftrain-t19": [*_T18_CHAIN, PSEUDO_T19_TRIED, SEGMENT_T19_TRIED, _cand("seg_t19")],
         "selftrain-t21": [*_T18_CHAIN, SEGMENT_T21_TRIED, _cand("seg_t21")],
         "selftrain-t22": [*_T18_CHAIN, SEGMENT_T21_TRIED, SEGMENT_T22_TRIED, _cand("seg_t22")],
         # its ends: "selftrain-t21" (runs/seg_w1/init.pt, runs/seg_t21/best.pt) first
         "wise-t21": WISE_T21_TRIED,
         "relu-depth": [DEPTHPOSE_RELU_TRIED, EXPORT_RELU_TRIED],
         "clamp-depth": [DEPTHPOSE_CLAMP_TRIED, EXPORT_CLAMP_TRIED],
         "offsets-t21": OFFSETS_T21_TRIED,
         "selftrain-t23": [*_T18_CHAIN, SEGMENT_T21_TRIED, SEGMENT_T22_TRIED, SEGMENT_T23_TRIED, _cand("seg_t23")]}
EXPORT_DEPTHPOSE = ("python -m export.onnx_export depthpose runs/depthpose/best.pt --out models/depthpose.onnx "
                    "--calib data/synth/val/dive2000 data/synth/val/dive2001 --int8 --manifest models/manifest.json "
                    "--name depthpose")
# the patch: the whole 16:9 frame at any resolution up to GoPro's 5.3K, as the net was trained (whole
# 1280x720 frames); shipped first with 1920x1080 and changed by export.set_patch on 2026-12-18 (the
# manifest's metadata_command), which leaves the network as it was
# the shipped segmentation net since 2026-12-24 (docs/decisions.md, "Twenty-first session", T21): the synthetic
# fine-tune above (runs/segment_cam, in the repo as models/torch/segment_synthetic.pt, which the tried commands
# start from), then three rounds of self-training on the real clip's choose half, each round's student the next
# one's teacher: T8's labels -> T14, T14's -> T15, T15's -> T18; each student the synthetic net widened to
# light2x and distilled towards it; then T18 trained on for as many steps again (T21)
SELFTRAIN = [c.replace("models/torch/segment_synthetic.pt", "runs/segment_cam/best.pt")
             for c in (*_TEACHER, PSEUDO_T10_TRIED, WIDEN_T14_TRIED, SEGMENT_T14_TRIED, _cand("seg_t14"),
                       PSEUDO_T15_TRIED, SEGMENT_T15_TRIED, _cand("seg_t15"), PSEUDO_T17_TRIED, SEGMENT_T18_TRIED,
                       SEGMENT_T21_TRIED)]
# --int8: the copy the runtime runs on the CPU (segment.int8), calibrated on the synthetic val dive and on
# the real clip's pseudo-labelled frames, so its ranges are those of the footage it runs on
EXPORT_SEGMENT = ("python -m export.onnx_export segment runs/seg_t21/best.pt --out models/segment.onnx "
                  "--patch 5312x2988 --overlap 0.1 --calib data/synth/val/dive2000 "
                  "--int8 --calib-real runs/pseudo/demo_t17.npz --calib-frames 16 "
                  "--manifest models/manifest.json --name segment")


def shown(cmd: str) -> str:
    return cmd.format(train=TRAIN, val=VAL, train_ft=TRAIN_FT, val_ft=VAL_FT)


def argv(cmd: str) -> list[str]:
    parts = shlex.split(shown(cmd))
    out = [sys.executable if parts[0] == "python" else parts[0]]
    for p in parts[1:]:
        out += sorted(glob.glob(p)) if "*" in p else [p]
    return out


def main() -> None:
    what = sys.argv[1] if len(sys.argv) > 1 else ""
    tried = sys.argv[2] if len(sys.argv) > 2 else "cam3"
    if what == "data":
        subprocess.run([sys.executable, "-m", "export.make_dataset", "--out", "data/synth", "--n-train", "12"], check=True)
        subprocess.run([sys.executable, "-m", "export.make_dataset", "--out", "data/synth", "--camera-val"], check=True)
        subprocess.run([sys.executable, "-m", "export.make_dataset", "--out", "data/synth", "--test"], check=True)
        subprocess.run([sys.executable, "-m", "export.make_dataset", "--out", "data/synth", "--test-oblique"],
                       check=True)
        subprocess.run([sys.executable, "-m", "export.make_dataset", "--out", "data/synth", "--camera-train"],
                       check=True)
        subprocess.run([sys.executable, "-m", "export.make_dataset", "--out", "data/synth", "--camera-check"],
                       check=True)
    elif what == "train":
        procs = [subprocess.Popen(argv(c)) for c in (DEPTHPOSE, SEGMENT)]
        if any(p.wait() for p in procs):
            sys.exit("training failed")
        subprocess.run(argv(SEGMENT_FT), check=True)
        for cmd in SELFTRAIN:
            subprocess.run(argv(cmd), check=True)
    elif what == "ship":
        subprocess.run(argv(EXPORT_DEPTHPOSE) + ["--command", shown(DEPTHPOSE)], check=True)
        chain = " && ".join(shown(c) for c in (SEGMENT, SEGMENT_FT, *SELFTRAIN))
        subprocess.run(argv(EXPORT_SEGMENT) + ["--command", chain], check=True)
        subprocess.run([sys.executable, "-c", _SAVE_TORCH], check=True)
        subprocess.run([sys.executable, "-m", "export.accuracy", "--dives", *sorted(glob.glob("data/synth/test/*"))],
                       check=True)
    elif what == "tried" and tried in TRIED:
        for cmd in TRIED[tried]:
            subprocess.run(argv(cmd), check=True)
    else:
        sys.exit(__doc__)


# the torch weights the ONNX graphs came from (for bench/models_bench.py and re-export)
_SAVE_TORCH = """
import pathlib, torch
pathlib.Path("models/torch").mkdir(exist_ok=True)
for name, run in (("depthpose", "depthpose"), ("segment", "seg_t21"), ("segment_synthetic", "segment_cam")):
    s = torch.load(f"runs/{run}/best.pt", map_location="cpu", weights_only=True)
    torch.save({"model": s["model"], "meta": s["meta"], "step": s["step"], "val": s.get("val", {})},
               f"models/torch/{name}.pt")
"""

if __name__ == "__main__":
    main()
