"""slam/viewer"""
