# Keyframe-edge noise for an external odometry of A-LOAM's quality whose poses carry no covariance:
# a random-walk drift model (odometry.external.drift_*), fitted with perfect loops on the A-LOAM
# odometry of KITTI 06, 07 and 09 and checked on 00, 05 and 08 (docs/results.md section 7.1):
#   pse-slam run DATA --odometry aloam_poses.txt -c configs/external_aloam.yaml
#   python -m slam.bench.real_odometry --sequences 08 --config configs/external_aloam.yaml
# Off by default: an odometry that drifts more than A-LOAM (e.g. 0.03 deg/m of heading bias) is held
# too stiffly by it and closes no loop; the fixed pose_graph.odom_* model is used then.
odometry:
  external:
    drift_rot_deg_per_sqrt_m: 0.01
    drift_trans_m_per_sqrt_m: 0.1
