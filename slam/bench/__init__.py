"""slam/bench"""
