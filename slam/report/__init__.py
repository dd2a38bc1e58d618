"""slam/report"""
