# Winter following (uavguide follow / mission), loaded by default: what differs from the
# defaults of pipeline/following/config.py FollowConfig, each with why. Nothing does:
# the defaults are the configuration that runs the missions. Override any key on the
# command line with --set key=value (nested: --set stanley.k_e=2.0).
