"""slam/cli"""
