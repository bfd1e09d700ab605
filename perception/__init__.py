"""uavguide.perception"""
