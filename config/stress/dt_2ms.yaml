# Stress: the paper scenario at control period dt = 0.002 s. The plant (RKMK4) is kept at <= 1 ms
# steps by plant_substeps = ceil(dt / 1 ms) = 2, with u held (zero-order hold) over the control period.
extends: ../paper.yaml
/**:
  ros__parameters:
    dt: 0.002
    plant_substeps: 2
