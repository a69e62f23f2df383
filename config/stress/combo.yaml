# Stress: combination. Sensor noise (as noise.yaml), actuator saturation at 1.5x the oracle's peak demand
# (as sat15.yaml, limits derived there) and one control period of input delay (as delay1.yaml), on the
# wide faults of faults_wide.yaml (half efficiency on five axes from t = 4 s).
/**:
  ros__parameters:
    extends: faults_wide.yaml        # this file is its changes over that one (see geonn_ros/scenario.py)
    plant:
      noise: {position: 0.005, attitude: 0.005, twist: 0.02}
      u_limit: [3.54, 8.46, 7.41, 45.8, 71.6, 105.6]
      input_delay_steps: 1
