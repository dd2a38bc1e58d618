# The training run of the shipped weights (loopclosure/weights/pse_match.pt):
#   pse-slam train --config configs/train/pse_match.yaml --out runs/pse_match \
#       --weights-out loopclosure/weights/pse_match.pt
# Worlds 100-107 (3 passes, places every 4 m), validation on world 900; seeds >= 1000 are the benchmark's.
seed: 0
epochs: 12
steps_per_epoch: 200
batch: 16
negatives: 2
lr: 0.002
positive_m: 6.0
negative_m: 20.0
threads: 1
loss:
  triplet_weight: 1.0
  rot_weight: 1.0
  branch_weight: 0.1
  margin: 0.5
  branch_margin: 1.0
  rotations_per_step: 2
