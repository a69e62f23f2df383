# Stress: sensor noise (docs/DESIGN.md section 5.8, eq. r-noise). Every controller sees white noise on its
# measured state: position 5 mm, attitude 0.005 rad (body rotation vector), twist 0.02 rad/s, m/s (std,
# per axis); the metrics stay on the true state. config/paper.yaml otherwise.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      noise: {position: 0.005, attitude: 0.005, twist: 0.02}
