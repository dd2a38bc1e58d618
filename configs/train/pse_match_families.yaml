# Third stage of the shipped weights (issue 21): fine-tune the second stage on two world families,
# the town and the suburb (slam/simulation/families.py), with 5-scan local maps and single scans, grids from both the dataset labels and the geometric segmenter. The industrial family
# is never trained on: its world 900 chooses the epoch (epoch 0 is the starting weights), its worlds
# >= 1000 measure.
# It starts from the second stage's weights (runs/pse_match_refine/best.pt, which shipped before it):
#   pse-slam train --config configs/train/pse_match_families.yaml --init runs/pse_match_refine/best.pt \
#       --worlds 100-101,suburb:100-103 --single-scans 100,suburb:100-101 --segmenters geometric,labels \
#       --val-world industrial:900 --out runs/pse_match_families
# (shipped until 2026-12-21; stage 4, configs/train/pse_match_porous.yaml, starts from it)
# 6 x 150 steps (4 min each) after 25 min of ray casting and projection: about 55 min on 2 busy CPU cores;
# the best epoch was 2 (validation recall@1 0.757 at epoch 0 -> 0.787).
seed: 2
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
