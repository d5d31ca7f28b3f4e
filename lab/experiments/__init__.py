"""One-off measurements behind numbers in docs/decisions.md that no benchmark table carries.

Each is a module with a ``main(argv)``, run from the repository root on rendered synthetic dives:

    python -m lab.experiments.gtpath data/synth/val_check/*          # the ground-truth path, worst class
    python -m lab.experiments.gtpath data/synth/val_check/* --set fusion.voxel_per_depth=0.0025
    python -m lab.experiments.stages data/synth/val_check/dive211[345]   # where its error enters
    python -m lab.experiments.coverage data/synth/val_camera/dive2101   # what the video filmed
    python -m lab.experiments.fullvote data/synth/val_camera/* data/synth/val_check/*
    python -m lab.experiments.signed data/synth/val_camera/dive2111     # signed error per major class
    python -m lab.experiments.icp_reg data/synth/val_camera/dive2111   # a registration offset?
    python -m lab.experiments.seg_depth data/synth/val_check/dive2115
    python -m lab.experiments.depth_blend data/synth/val_camera/*     # the network's depth error shrunk
    python -m lab.experiments.hires                                      # needs torch (export extras)
    python -m lab.experiments.label_shift runs/seg_t1/cand.onnx --source data/synth/train_camera/dive1100
    python -m lab.experiments.adabn --mode dive --out runs/adabn        # needs torch and ../shared/data/reef
    python -m lab.experiments.colour_transfer --space lab --out runs/colour   # the same, colours per dive

They print rather than write a results file: docs/decisions.md quotes their output with the date,
next to the rule each was read against. Unlike bench/'s tables they are not rerun by bench.run;
tests/test_experiments.py checks that each still imports and parses its arguments.
"""
