# Virtual viewpoints (hloc_rendernet.virtual_views): the RenderNet paper's InLoc scheme.
# Around each scan the camera centre moves horizontally by `distance` to front / back / left / right
# (relative to the scan's yaw-0 direction), and takes 12 yaws every 30 degrees at pitch 0.
# The paper uses 5 m on DUC1 and 2.5 m on DUC2; these are scaled to the generated buildings
# (DUC1: rooms 5-8 m, DUC2: rooms 3-4.5 m and 1.7-2.1 m corridors). To tune.
distance: 2.0
directions: [front, back, left, right]
yaws: [0, 30, 60, 90, 120, 150, 180, 210, 240, 270, 300, 330]
pitch: 0
camera: null                 # null: the camera of the scan's cutouts

# Validity
min_coverage: 0.5            # fraction of the view's 8 x 8 cells that receive a projected point
free_space_margin: 0.3       # metres beyond the virtual centre that must be free toward the scan
free_space_window: 1         # half-size of the XYZ window read along that ray (subsampled pixels)
coverage_k: 6                # nearest database cutouts projected for the default coverage
coverage_stride: 4           # subsampling of their XYZcut (pixels)
coverage_cell: 8             # coverage cell size (pixels of the virtual view)
coverage_angle_weight: 2.0   # ranking of the cutouts: metres per unit of (1 - cos angle)
coverage_min_depth: 0.1
cache_size: 256              # subsampled XYZ maps kept in memory

floors:
  DUC1:
    distance: 2.0
  DUC2:
    distance: 1.2
