# The paper scenario with the adaptive NN law (nn.variant adaptive, docs/robust_variant.md Part II): no
# input-gain bound; each axis's input gain is measured online. Actuator limits, if known: plant.u_limit
# (or nn.adaptive.u_limit). Not the recommended default yet (config/robust.yaml is): it holds every stress
# case at 1, 5 and 10 ms, but combo at 10 ms within 5 % of its bound (docs/robust_variant.md II.6).
/**:
  ros__parameters:
    extends: paper.yaml              # this file is its changes over that one (see geonn_ros/scenario.py)
    nn:
      variant: adaptive
