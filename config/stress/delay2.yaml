# Stress: input delay of 2 control period(s) (docs/DESIGN.md section 5.8): the wrench commanded at step k
# is applied over step k + 2. config/paper.yaml otherwise.
/**:
  ros__parameters:
    extends: ../paper.yaml           # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      input_delay_steps: 2
