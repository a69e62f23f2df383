# Stress: strong disturbance. d = amp sin(2 pi t / period) with amp x3 and period 10 s (paper: 30 s);
# config/paper.yaml otherwise.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      disturbance_amplitude: [-1.5, -1.5, -1.5, -3.0, -3.0, -3.0]   # 3 x paper
      disturbance_period: 10.0
