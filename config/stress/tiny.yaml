# Stress (issue 18): the lightest vehicle of the suite, inertia and mass about 0.02 (input gains about 50,
# 50x the paper's): the top of the input-gain range 0.05-50 (heavy20 is its bottom). config/paper.yaml otherwise.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      inertia_base: [0.02, 0.021, 0.019, 0.022]
      inertia_random: 0.004
      inertia_osc: 0.002
