# KITTI odometry (HDL-64E, 10 Hz). Only what differs from the defaults (`pse-slam dump-config`).
data:
  max_range: 100.0
  min_range: 2.0
  azimuth_timestamps: always # real KITTI scans are not motion-compensated: derive times from azimuth to deskew
keyframes:
  distance_m: 2.0
  angle_deg: 20.0
loop_closure:
  descriptor: scan-context
  exclusion_seconds: 30.0
