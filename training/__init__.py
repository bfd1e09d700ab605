"""uavguide.training"""
