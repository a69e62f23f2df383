"""The uncertain Euler-Poincare plant on SE(3) (eq. agentdynamics, docs/DESIGN.md section 5), batched.

xi' = I^-1 ad_xi^T I xi + I^-1 E u + mu(g, xi) + d(t),   g' = g xi^,
with diagonal time-varying inertia I(t), actuator efficiency E(t) (faults), mu = I^-1 w_ext,
w_ext = [r_c x f_g ; f_g] - c xi (gravity through a shifted centre of mass, viscous drag) and
an additive disturbance d(t) [acceleration units]. Leading axis = agent.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import fast
from .groups.se3 import exp_se3
from .groups.so3 import cross3

TWO_PI = 2.0 * np.pi


def ad_transpose_apply(xi, mu):
    """ad_xi^T mu for xi = [omega; v], mu = [mu_w; mu_v]: [mu_w x omega + mu_v x v ; mu_v x omega]."""
    w, v = xi[..., :3], xi[..., 3:]
    mw, mv = mu[..., :3], mu[..., 3:]
    return np.concatenate([cross3(mw, w) + cross3(mv, v), cross3(mv, w)], axis=-1)


@dataclass
class RigidBodyModel:
    """True dynamics of B rigid bodies; every array has leading axis B.

    inertia_diag:  (B, 6) diag(Ix, Iy, Iz, m, m, m) at rest [kg m^2, kg]
    inertia_osc:   (B,) amplitude a of the added a sin(2 pi t / T_I) I6, period inertia_period [s]
    gravity:       (3,) world gravity [m/s^2]; com: (B, 3) centre-of-mass shift [m]
    drag:          (B,) viscous coefficient c in -c xi [N s/m, N m s]
    dist_amp:      (B, 6) d(t) = dist_amp sin(2 pi t / dist_period) [m/s^2, rad/s^2]
    fault_mask:    (B, 6) axes whose efficiency drops for t > fault_start:
                   e = fault_base + fault_amp sin^2(2 pi t / fault_period)
    """

    inertia_diag: np.ndarray
    inertia_osc: np.ndarray
    inertia_period: float = 30.0
    gravity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    com: np.ndarray | None = None
    drag: np.ndarray | None = None
    dist_amp: np.ndarray | None = None
    dist_period: float = 30.0
    fault_mask: np.ndarray | None = None
    fault_start: np.ndarray | None = None
    fault_base: np.ndarray | None = None
    fault_amp: np.ndarray | None = None
    fault_period: float = 30.0

    def __post_init__(self):
        self.inertia_diag = np.atleast_2d(np.asarray(self.inertia_diag, dtype=float))
        B = self.inertia_diag.shape[0]
        z = np.zeros

        def arr(x, shape):
            return z(shape) if x is None else np.broadcast_to(np.asarray(x, dtype=float), shape).copy()
        self.inertia_osc = arr(self.inertia_osc, (B,))
        self.gravity = arr(self.gravity, (3,))
        self.com = arr(self.com, (B, 3))
        self.drag = arr(self.drag, (B,))
        self.dist_amp = arr(self.dist_amp, (B, 6))
        self.fault_mask = z((B, 6), bool) if self.fault_mask is None else \
            np.broadcast_to(np.asarray(self.fault_mask, dtype=bool), (B, 6)).copy()
        self.fault_start = arr(self.fault_start, (B,))
        self.fault_base = np.ones(B) if self.fault_base is None else arr(self.fault_base, (B,))
        self.fault_amp = arr(self.fault_amp, (B,))

    def kernel_args(self):
        """The parameter arrays in the order the compiled kernels (fast.py) take them."""
        return (self.inertia_diag, self.inertia_osc, float(self.inertia_period), self.gravity, self.com, self.drag,
                self.dist_amp, float(self.dist_period), self.fault_mask, self.fault_start, self.fault_base,
                self.fault_amp, float(self.fault_period))

    @property
    def batch(self) -> int:
        return self.inertia_diag.shape[0]

    # --- time-varying parameters -------------------------------------------------------
    def inertia(self, t):
        """diag I(t), (B, 6)."""
        return self.inertia_diag + (self.inertia_osc * np.sin(TWO_PI * t / self.inertia_period))[:, None]

    def efficiency(self, t):
        """diag E(t) in (0, 1], (B, 6); identity until fault_start (strictly after it faults)."""
        e = self.fault_base + self.fault_amp * np.sin(TWO_PI * t / self.fault_period) ** 2
        active = self.fault_mask & (t > self.fault_start)[:, None]
        return np.where(active, e[:, None], 1.0)

    def disturbance(self, t):
        return self.dist_amp * np.sin(TWO_PI * t / self.dist_period)

    def external_wrench(self, t, g, xi, inertia=None):
        """w_ext = [r_c x f_g ; f_g] - c xi with f_g = m R^T gravity, body frame, (B, 6)."""
        inertia = self.inertia(t) if inertia is None else inertia
        R = g[..., :3, :3]
        f_g = inertia[:, 3:4] * np.einsum('bji,j->bi', R, self.gravity)
        w = np.concatenate([cross3(self.com, f_g), f_g], axis=-1)
        return w - self.drag[:, None] * xi

    def drift(self, t, g, xi):
        """Everything in xi' except the control: I^-1 ad^T_xi I xi + mu + d, (B, 6)."""
        Id = self.inertia(t)
        return (ad_transpose_apply(xi, Id * xi) + self.external_wrench(t, g, xi, Id)) / Id \
            + self.disturbance(t)

    def input_gain(self, t):
        """diag of the input matrix B = I^-1 E, (B, 6)."""
        return self.efficiency(t) / self.inertia(t)

    def accel(self, t, g, xi, u):
        """xi' (eq. agentdynamics), (B, 6)."""
        return self.drift(t, g, xi) + self.input_gain(t) * u


def dexpinv_se3_apply(theta, eta):
    """Theta' for g = g0 exp(Theta), g^-1 g' = eta^: dexp^-1_{-Theta} eta to 4th order,
    eta + 1/2 ad_Theta eta + 1/12 ad_Theta^2 eta (RKMK4 on the right-multiplied group)."""
    a1 = _ad_apply(theta, eta)
    return eta + 0.5 * a1 + _ad_apply(theta, a1) / 12.0


def _ad_apply(xi, eta):
    """ad_xi eta = [w x w' ; w x v' + v x w'] for xi = [w; v], eta = [w'; v']."""
    w, v = xi[..., :3], xi[..., 3:]
    we, ve = eta[..., :3], eta[..., 3:]
    return np.concatenate([cross3(w, we), cross3(w, ve) + cross3(v, we)], axis=-1)


def step_rkmk4(model: RigidBodyModel, t, h, g, xi, u, substeps: int = 1, backend: str = 'auto'):
    """Advance (g, xi) over [t, t+h] with u held (zero-order hold) by Runge-Kutta-Munthe-Kaas 4.

    The configuration stays on SE(3) (g is only ever multiplied by exp of se(3) elements).
    With numba installed the compiled twin in fast.py runs instead (``backend='numpy'`` forces this code).
    """
    if backend != 'numpy' and fast.HAVE_NUMBA:
        g, xi = np.array(g, dtype=float), np.array(xi, dtype=float)
        kernel = fast.rkmk4_se3_parallel if g.shape[0] >= fast.PARALLEL_MIN_AGENTS else fast.rkmk4_se3
        kernel(float(t), float(h), int(substeps), g, xi, np.ascontiguousarray(u, dtype=float), *model.kernel_args())
        return g, xi
    hs = h / substeps
    for s in range(substeps):
        ts = t + s * hs
        a1 = model.accel(ts, g, xi, u)
        k1 = xi
        th = 0.5 * hs * k1
        xi2 = xi + 0.5 * hs * a1
        a2 = model.accel(ts + 0.5 * hs, g @ exp_se3(th), xi2, u)
        k2 = dexpinv_se3_apply(th, xi2)
        th = 0.5 * hs * k2
        xi3 = xi + 0.5 * hs * a2
        a3 = model.accel(ts + 0.5 * hs, g @ exp_se3(th), xi3, u)
        k3 = dexpinv_se3_apply(th, xi3)
        th = hs * k3
        xi4 = xi + hs * a3
        a4 = model.accel(ts + hs, g @ exp_se3(th), xi4, u)
        k4 = dexpinv_se3_apply(th, xi4)
        g = g @ exp_se3(hs / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
        xi = xi + hs / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
    return g, xi
