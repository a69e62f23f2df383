# Stress: actuator saturation at 1.0x the oracle's peak demand (docs/DESIGN.md section 5.8, eq. r-sat).
# plant.u_limit per axis [N m x 3, N x 3] = 1.0 x the oracle's max |u_i| on config/paper.yaml, measured
# (seed 0, 30 s, max over the three agents and over the whole run incl. the initial transient, max over
# control periods 1, 5 and 10 ms): [2.36, 5.64, 4.94, 30.55, 47.74, 70.37]. The fault efficiency acts
# after the limit (ceiling E u_limit). nn.variant adaptive takes these limits for its anti-windup
# (nn.adaptive.u_limit 0: the plant's). config/paper.yaml otherwise.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      u_limit: [2.36, 5.64, 4.94, 30.55, 47.74, 70.37]
