# KITTI odometry (HDL-64E, 10 Hz). Only what differs from the defaults (`pse-slam dump-config`).
data:
  max_range: 100.0
  min_range: 2.0
  # auto (the default, written out to say why not `always`): the scans decide whether they are deskewed
  # (slam.odometry.deskew.check_sweep_distortion, one INFO line per run). Published KITTI odometry scans
  # are already motion-compensated, and the real frames here agree (docs/results.md, "Deskew"); a raw
  # KITTI-format recording is still deskewed.
  azimuth_timestamps: auto
keyframes:
  distance_m: 2.0
  angle_deg: 20.0
loop_closure:
  descriptor: scan-context
  exclusion_seconds: 30.0
