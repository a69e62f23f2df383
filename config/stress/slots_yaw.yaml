# Stress: rotated formation slots. Every agent's slot g_bar_l0 turned by the rotation vector
# [0, 0, 0.6] rad (yaw) in the leader's frame; slot positions and initial states as in config/paper.yaml.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    agent_1: {offset_rotvec: [0.0, 0.0, 0.6]}
    agent_2: {offset_rotvec: [0.0, 0.0, 0.6]}
    agent_3: {offset_rotvec: [0.0, 0.0, 0.6]}
