"""uavguide.datasets"""
