# The paper scenario with the adaptive NN law (nn.variant adaptive, docs/robust_variant.md Part II): no
# input-gain bound; each axis's input gain is measured online. Actuator limits, if known: plant.u_limit
# (or nn.adaptive.u_limit). Not the recommended default yet (config/robust.yaml is): it diverges with two
# periods of input delay and misses under strong sensor noise at 10 ms (docs/robust_variant.md II.6).
/**:
  ros__parameters:
    extends: paper.yaml              # this file is its changes over that one (see geonn_ros/scenario.py)
    nn:
      variant: adaptive
