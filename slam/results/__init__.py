"""slam/results"""
