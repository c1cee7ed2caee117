# The checkerboard of the real GMSL fisheye captures in ../shared/data (ros_gmsl_mono, ros_gmsl_stereo):
# 8 x 6 inner corners (9 x 7 squares, dark corner squares), ids row * cols + col.
# The square size is NOT stated by the source.  0.039 m is an inference: the source's published
# stereo baseline (0.117, ROS calibrator units) over the baseline measured here in squares (~3.0).
# Intrinsics do not depend on it; lengths (baseline, board poses) scale with it.
type: checkerboard
rows: 6
cols: 8
square: 0.039
