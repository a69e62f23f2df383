# Stress: heavier bodies. Every agent's inertia and mass x3 (at rest, the random part and the
# oscillation, so I(t) = 3 I_paper(t) draw for draw and stays positive: min 3 x 0.6 - 3 x 0.5 = 0.3),
# centre of mass shifted 0.15 m (3x the paper's 0.05 m). Everything else is config/paper.yaml.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      inertia_base: [2.1, 2.4, 1.8, 2.4]     # 3 x [0.7, 0.8, 0.6, 0.8]
      inertia_random: 3.0                    # 3 x 1.0
      inertia_osc: 1.5                       # 3 x 0.5
      com_shift: [0.15, 0.0, 0.0]            # [m]
