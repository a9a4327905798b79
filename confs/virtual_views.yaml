# Virtual viewpoints (hloc_rendernet.virtual_views): the RenderNet paper's InLoc scheme, over
# virtual_views.default_conf, which holds every key and its default (this file sets only what differs).
# Around each scan the camera centre moves horizontally by `distance` to front / back / left / right
# (relative to the scan's yaw-0 direction), and takes 12 yaws every 30 degrees at pitch 0.
# The paper uses 5 m on DUC1 and 2.5 m on DUC2; these are scaled to the generated buildings
# (DUC1: rooms 5-8 m, DUC2: rooms 3-4.5 m and 1.7-2.1 m corridors).
floors:
  DUC1:
    distance: 2.0
  DUC2:
    distance: 1.2
