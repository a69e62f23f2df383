# The paper's formation study (Section V-B) with the choices of docs/DESIGN.md section 5.
# ROS 2 params-file format: usable with `--ros-args --params-file config/paper.yaml`;
# every node reads the `/**` section. Vectors are flat lists; rotations are rotation vectors [rad].
/**:
  ros__parameters:
    seed: 0                      # inertia draws and V_hat(0) come from generators seeded by (seed, agent id)
    dt: 0.001                    # control period [s]; zero-order hold of u over it
    duration: 30.0               # [s]
    plant_substeps: 1            # RKMK4 substeps per control period
    gravity: [0.0, 0.0, -10.0]   # [m/s^2], world frame, z up
    settle_time: 3.0             # metrics window starts here [s]
    diverge_pos_err: 1000.0      # [m] a run counts as diverged past this position error

    gains:                       # nominal PD-type gains (agents and leader)
      kp: 1.0
      Gamma_diag: [10.0, 10.0, 10.0]
      K_diag: [5.0, 5.0, 5.0]
      A_diag: [4.0, 4.0, 4.0, 4.0, 4.0, 4.0]

    nn:
      hidden: 50
      varsigma: 0.1
      rho1: 800.0
      rho2: 2.0
      gamma1: 2.0
      gamma2: 0.7
      alpha1: 0.5
      alpha2: 0.5
      varpi: 0.0                 # assumed ideal-weight bound for the r1 monitor
      update_order: learn_first  # learn_first: u_k = W_{k+1} sigma_k; act_first: u_k = W_k sigma_k (see README)
      variant: paper             # paper: eqs. w3, v3, gradwg1 (the keys above); robust: the law below (docs/robust_variant.md)
      robust:                    # nn.variant robust: u = W phi(V x) - k_d s, W' = -k_w s phi^T - nu |s| W
        k_w: 20000.0             # learning rate of W on s phi^T
        k_d: 200.0               # damping on s = (xi~ - xi*) + lam d^L psi((g*)^-1 g~)
        lam: 1.0                 # configuration weight in s [1/s]
        eps: 1.0                 # phi = sigma / sqrt(eps + |sigma|^2)
        nu: 1.0                  # e-modification; ||W|| <= k_w / nu
        b_max: 3.0               # input gain ||I^-1 E|| the discretization is built for; stable below 2 b_max (eq. r-h)

    leader:                      # I0 = I6, g0(0) = I, xi0(0) = 0, tracks
      inertia_diag: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]   # exp(ref_offset^) exp(ref_amplitude sin(ref_omega t) ref_direction^)
      initial_position: [0.0, 0.0, 0.0]
      initial_rotvec: [0.0, 0.0, 0.0]
      initial_twist: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      ref_offset: [0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
      ref_amplitude: 0.2
      ref_omega: 0.1
      ref_direction: [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]

    plant:                       # true dynamics, unknown to the NN and PD controllers
      inertia_base: [0.7, 0.8, 0.6, 0.8]     # Ix, Iy, Iz, m at rest, plus U(0, inertia_random) each
      inertia_random: 1.0
      inertia_osc: 0.5                       # + inertia_osc sin(2 pi t / inertia_period) I6
      inertia_period: 30.0
      com_shift: [0.05, 0.0, 0.0]            # [m]
      drag: 0.7                              # viscous -drag xi
      disturbance_amplitude: [-0.5, -0.5, -0.5, -1.0, -1.0, -1.0]   # d = amp sin(2 pi t / period)
      disturbance_period: 30.0

    agent_ids: [1, 2, 3]
    agent_1:
      offset_position: [0.0, 0.0, 10.0]      # g_bar_10
      offset_rotvec: [0.0, 0.0, 0.0]
      initial_position: [0.0, 1.0, 4.0]
      initial_rotvec: [0.0, 0.0, 0.0]
      initial_twist: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
      fault_axes: [0, 4]                     # efficiency e = base + amp sin^2(2 pi t / period) for t > start
      fault_start: 4.0
      fault_base: 0.1
      fault_amp: 0.4
      fault_period: 30.0
    agent_2:
      offset_position: [-10.0, 0.0, 0.0]
      offset_rotvec: [0.0, 0.0, 0.0]
      initial_position: [-5.0, -1.0, 0.0]
      initial_rotvec: [0.2, -0.2, 0.2]
      initial_twist: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
      fault_axes: [0, 4]
      fault_start: 4.0
      fault_base: 0.5
      fault_amp: 0.0
      fault_period: 30.0
    agent_3:
      offset_position: [0.0, -10.0, 0.0]
      offset_rotvec: [0.0, 0.0, 0.0]
      initial_position: [-1.0, -5.0, 0.0]
      initial_rotvec: [0.4, -0.4, 0.4]
      initial_twist: [0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
      fault_axes: [0, 4]
      fault_start: 4.0
      fault_base: 0.5
      fault_amp: 0.0
      fault_period: 30.0

# Only the `/**` section: the scenario loader (sim, run, every node's `config`) refuses another
# node's section, as it would not read it. Node parameters go on the command line, e.g. the
# plant's `wrench_timeout` (lockstep default 2.0 s): `--ros-args -p wrench_timeout:=2.0`.
