# Stress: light bodies. Every agent's inertia and mass ~0.12-0.2 (at rest 0.12-0.15 plus U(0, 0.05) each,
# oscillation 0.02, so I(t) in [0.10, 0.22]): input gains |I^-1 E| up to ~10 before the faults (the paper's
# bodies: up to 4.7). Everything else is config/paper.yaml.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      inertia_base: [0.12, 0.13, 0.11, 0.14]
      inertia_random: 0.05
      inertia_osc: 0.02
