# A fourth stage of the PSE-Match weights, tried and NOT shipped (issue 21, docs/results.md section
# 18: no gain on the worlds it was measured on, so the shipped weights stay the third stage).
# Fine-tune the third stage (runs/pse_match_families/best.pt = loopclosure/weights/pse_match.pt) on
# the keyframe maps a SLAM run builds (`sequence_place_set`: every 3 m of travel, the scans within
# +-10 m, voxelised at 0.3 m, as the default `accumulate` builder), where a positive is a revisit
# (at least `min_travel_gap_m` of travel apart), not the next keyframe. Two simulated drives with
# traffic, a town and a suburb (seeds no benchmark uses), plus one place world of each and the
# town's single scans so that `describe` on single scans keeps working; grids from the labels and
# the geometric segmenter. The epoch is chosen on the drive through industrial world 900 (a family
# never trained on), its revisits against its first visits. Best epoch 2 (validation recall@1
# 0.505 at epoch 0 -> 0.559), 6 x 150 steps of about 3 min each on 2 busy cores.
#   pse-slam simulate runs/drives/town102 --seed 102 --traffic 6
#   pse-slam simulate runs/drives/suburb104 --seed 104 --world suburb --traffic 6
#   pse-slam simulate runs/drives/industrial900 --seed 900 --world industrial --traffic 6
#   pse-slam train --config configs/train/pse_match_slam_maps.yaml --init runs/pse_match_families/best.pt --worlds 100,suburb:100 --single-scans 100 \
#       --sequence runs/drives/town102/sequences/00 --sequence runs/drives/suburb104/sequences/00 \
#       --segmenters geometric,labels --val-sequence runs/drives/industrial900/sequences/00 \
#       --out runs/pse_match_slam_maps
seed: 3
epochs: 6
steps_per_epoch: 150
batch: 16
negatives: 2
lr: 0.0005
positive_m: 9.0
negative_m: 20.0
min_travel_gap_m: 60.0
threads: 1
loss:
  triplet_weight: 1.0
  rot_weight: 1.0
  branch_weight: 0.1
  margin: 0.5
  branch_margin: 1.0
  rotations_per_step: 2
