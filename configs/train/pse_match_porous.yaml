# Stage 3's recipe again (configs/train/pse_match_families.yaml), from the stage-3 weights, on grids
# of the geometric segmenter as it is now: its porosity test (each training map carries its centre
# scan as the view, as SLAM's keyframe maps do) and its rough-ground test (issue 21, 2026-12-21).
# The stage-3 grids were made before both. Same worlds: town 100-101 and suburb 100-103 (5-scan maps),
# single scans of town 100 and suburb 100-101, labels and geometric grids; industrial 900 chooses
# the epoch (epoch 0 = the starting weights); industrial >= 1000 and the SLAM worlds measure.
#   pse-slam train --config configs/train/pse_match_porous.yaml --init runs/pse_match_families/best.pt \
#       --worlds 100-101,suburb:100-103 --single-scans 100,suburb:100-101 --segmenters geometric,labels \
#       --val-world industrial:900 --out runs/pse_match_porous --weights-out loopclosure/weights/pse_match.pt
# The shipped weights since 2026-12-21 (docs/results.md section 21). 25 min of ray casting and
# projection, then 6 x 150 steps of 3-4 min on 2 busy CPU cores; best epoch 2 (validation recall@1
# 0.765 at epoch 0 -> 0.775).
seed: 4
epochs: 6
steps_per_epoch: 150
batch: 16
negatives: 2
lr: 0.0005
positive_m: 9.0
negative_m: 20.0
threads: 1
loss:
  triplet_weight: 1.0
  rot_weight: 1.0
  branch_weight: 0.1
  margin: 0.5
  branch_margin: 1.0
  rotations_per_step: 2
