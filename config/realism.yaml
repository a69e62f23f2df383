# The paper scenario with a non-ideal plant (docs/DESIGN.md section 5.8) and the robust NN law:
# the controllers see noisy, one period late states; the actuators apply the commanded wrench one
# period late and saturate. The metrics of `sim --json` / `run --json` stay on the true state
# (each agent's `measured` object: the same figures on what its controller saw).
/**:
  ros__parameters:
    extends: paper.yaml              # this file is its changes over that one (see geonn_ros/scenario.py)
    nn:
      variant: robust
    plant:
      noise:                         # white, per axis, drawn per (seed, agent id, step): eq. r-noise
        position: 0.005              # [m] std of n_p, world frame: p_m = p + n_p (a number: every axis; or [x, y, z])
        attitude: 0.005              # [rad] std of n_R, body rotation vector on the right: R_m = R exp(n_R^)
        twist: 0.02                  # [rad/s, m/s] std of n_xi on [omega; v] (a number, or 6 values)
      u_limit: [20.0, 20.0, 20.0, 60.0, 60.0, 60.0]   # |u| per axis [N m x 3, N x 3], before the fault efficiency; 0: unlimited
      input_delay_steps: 1           # the wrench of step k is applied over step k + 1 (control periods)
      output_delay_steps: 1          # the state measured at step k is the true state of step k - 1
