"""slam/training"""
