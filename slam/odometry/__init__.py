"""slam/odometry"""
