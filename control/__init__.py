"""uavguide.control"""
