"""slam/local_maps"""
