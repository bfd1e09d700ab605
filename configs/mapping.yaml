# Summer mapping flight (uavguide map): MappingConfig (pipeline/mapping/config.py) with its
# nested view (perception/road/centreline.py), guidance (control/guidance_config.py), lip
# (perception/road/road_end.py), road, mapper and drone configs. This file holds only what
# differs from those defaults; today nothing does. Override any key with --set, nested ones
# by path: --set guidance.speed_max=5 --set road.fit_points=3000 --set mapper.bin_m=1.0
{}
