# The paper scenario with the robust NN law (nn.variant robust, docs/robust_variant.md); its
# gains are the nn.robust block of config/paper.yaml. Stress cases: set nn.variant robust there.
/**:
  ros__parameters:
    extends: paper.yaml              # this file is its changes over that one (see geonn_ros/scenario.py)
    nn:
      variant: robust
