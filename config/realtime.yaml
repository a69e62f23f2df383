# Real time (`geonn-ros run --config config/realtime.yaml --realtime`): the paper scenario with the
# robust NN law (nn.variant robust, docs/robust_variant.md), which holds at a 5 ms control period.
# In --realtime the scenario's dt is the agents' control period, the plant's publish period and the
# leader's timer period; the plant integrates on its own <= 1 ms timer whatever dt is (docs/REALTIME.md).
# `geonn-ros sim --config config/realtime.yaml` is the lockstep twin (u held over 5 ms, plant at 1 ms).
/**:
  ros__parameters:
    extends: robust.yaml             # paper.yaml with nn.variant robust (see geonn_ros/scenario.py)
    dt: 0.005                        # control period [s]: 200 Hz
    plant_substeps: 5                # lockstep twin: RKMK4 at 1 ms under the 5 ms zero-order hold
