# Stress: the paper scenario at control period dt = 0.002 s. The plant (RKMK4) is kept at <= 1 ms
# steps by plant_substeps = ceil(dt / 1 ms) = 2, with u held (zero-order hold) over the control period.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    dt: 0.002
    plant_substeps: 2
