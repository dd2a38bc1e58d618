"""slam/evaluation"""
