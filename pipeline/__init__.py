"""uavguide.pipeline"""
