# Second stage of the shipped weights: fine-tune the first stage (configs/train/pse_match.yaml) on the
# same worlds with grids from both the dataset labels and the geometric segmenter, so that the
# descriptor holds up on unlabelled data, and with positives out to 9 m for larger shifts:
#   pse-slam train --config configs/train/pse_match_refine.yaml --init runs/pse_match/best.pt \
#       --segmenters geometric,labels --out runs/pse_match_refine --weights-out loopclosure/weights/pse_match.pt
seed: 1
epochs: 4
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
