# Stress: strong disturbance. d = amp sin(2 pi t / period) with amp x3 and period 10 s (paper: 30 s);
# config/paper.yaml otherwise.
extends: ../paper.yaml
/**:
  ros__parameters:
    plant:
      disturbance_amplitude: [-1.5, -1.5, -1.5, -3.0, -3.0, -3.0]   # 3 x paper
      disturbance_period: 10.0
