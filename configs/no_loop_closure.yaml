# Odometry and keyframe graph only: the "before" trajectory, for comparisons.
loop_closure:
  enabled: false
