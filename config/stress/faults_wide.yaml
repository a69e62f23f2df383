# Stress: wide faults. Every agent loses half its efficiency (e = 0.5, constant) on five of its six
# input axes (0, 2, 3, 4, 5) from t = 4 s; config/paper.yaml otherwise.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    agent_1: {fault_axes: [0, 2, 3, 4, 5], fault_start: 4.0, fault_base: 0.5, fault_amp: 0.0}
    agent_2: {fault_axes: [0, 2, 3, 4, 5], fault_start: 4.0, fault_base: 0.5, fault_amp: 0.0}
    agent_3: {fault_axes: [0, 2, 3, 4, 5], fault_start: 4.0, fault_base: 0.5, fault_amp: 0.0}
