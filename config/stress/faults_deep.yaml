# Stress: deep faults. Every agent's efficiency on the paper's two faulty axes (0, 4) is
# e = 0.2 + 0.3 sin^2(2 pi t / 30 s) from t = 2 s (down to 20 %); config/paper.yaml otherwise.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    agent_1: {fault_axes: [0, 4], fault_start: 2.0, fault_base: 0.2, fault_amp: 0.3}
    agent_2: {fault_axes: [0, 4], fault_start: 2.0, fault_base: 0.2, fault_amp: 0.3}
    agent_3: {fault_axes: [0, 4], fault_start: 2.0, fault_base: 0.2, fault_amp: 0.3}
