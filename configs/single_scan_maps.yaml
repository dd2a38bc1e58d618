# Ablation: describe and verify each keyframe with its own scan instead of an accumulated local map.
local_map:
  kind: scan
