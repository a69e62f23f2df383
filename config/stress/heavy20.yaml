# Stress: very heavy bodies. Every agent's inertia and mass ~20 (at rest 18-20 plus U(0, 2) each, oscillation
# 2, so I(t) in [16, 24]): input gains |I^-1 E| ~0.04-0.06 before the faults, down to ~0.005 in them (the
# paper's bodies: 0.04-4.7). Centre of mass shifted 0.15 m as in heavy.yaml. Everything else is config/paper.yaml.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      inertia_base: [18.0, 19.0, 17.0, 20.0]
      inertia_random: 2.0
      inertia_osc: 2.0
      com_shift: [0.15, 0.0, 0.0]            # [m]
