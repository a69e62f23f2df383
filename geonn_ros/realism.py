"""Plant realism as scenario data (docs/DESIGN.md section 5.8): sensor noise, actuator saturation, delay.

Every effect is off by default (``RealismSpec()``): then :class:`PlantRealism` hands the plant's
own arrays back unchanged and the closed loop is the ideal one, bit for bit.

- **Sensor noise** on the measured pose and twist (eq. r-noise):
  ``g_m = (R exp(n_R^), p + n_p)``, ``xi_m = xi + n_xi``, with ``n_p ~ N(0, diag s_p^2)`` in the
  world frame [m], ``n_R ~ N(0, diag s_R^2)`` a body-frame rotation vector applied on the right
  [rad] and ``n_xi ~ N(0, diag s_xi^2)`` on the body twist ``[omega; v]`` [rad/s, m/s]. ``g_m`` is
  a group product of SE(3) elements, ``T(n_p) g exp([n_R; 0]^)`` with ``T`` a pure translation, so it
  stays on SE(3) (no re-orthonormalisation). The 12 standard normals of agent ``id`` at step ``k``
  are a pure function of ``(seed, id, k)`` (:func:`noise_draws`: a counter-based Philox stream
  keyed by ``(seed, id, 2)``, counter ``k``), so the simulator and the plant node draw the same
  numbers whatever the order in which messages arrive.
- **Input delay** ``d_in`` [control periods]: the wrench commanded at step ``k`` is applied over
  step ``k + d_in`` (zero before the first one arrives, eq. r-delay-in).
- **Actuator saturation** (eq. r-sat): per axis ``u_a = clip(u, -u_limit, u_limit)`` (torque then
  force; 0 = unlimited), applied by the plant to the (delayed) commanded wrench before the fault
  efficiency ``E(t)`` of the dynamics: the delivered wrench is ``E sat(u)`` (an actuator that lost
  efficiency also loses reach, its ceiling is ``E u_limit``).
- **Output delay** ``d_out`` [control periods]: the state measured at step ``k`` is the true state
  of step ``max(k - d_out, 0)`` (eq. r-delay-out), stamped with step ``k``: the controller does not
  know its measurement is old. Noise is drawn for step ``k`` (the measurement's time).

Real time (the plant node, ``realtime:=true``): steps are the publish grid's samples (output delay
and noise by publish index), and the input delay is ``d_in * publish_period`` of wall time
(:meth:`PlantRealism.apply_at`).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .backend import compiled
from .groups.se3 import exp_se3_into
from .groups.so3 import exp_so3

#: third word of the noise generator's seed: (seed, id, 0) draws the inertia, (seed, id, 1) V_hat(0)
NOISE_STREAM = 2
NOISE_WIDTH = 12                 # normals per agent and step: n_p[3], n_R[3], n_xi[6]


def _zeros(n):
    return field(default_factory=lambda: np.zeros(n))


@dataclass(frozen=True)
class RealismSpec:
    """The plant's non-idealities (scenario keys ``plant.noise.*``, ``plant.u_limit``,
    ``plant.input_delay_steps``, ``plant.output_delay_steps``); the defaults are the ideal plant."""

    noise_position: np.ndarray = _zeros(3)     # std of n_p per world axis [m]
    noise_attitude: np.ndarray = _zeros(3)     # std of n_R per body axis [rad]
    noise_twist: np.ndarray = _zeros(6)        # std of n_xi per body axis [rad/s x 3, m/s x 3]
    u_limit: np.ndarray = _zeros(6)            # |u_a| <= u_limit per axis [N m x 3, N x 3]; 0: unlimited
    input_delay_steps: int = 0
    output_delay_steps: int = 0

    @property
    def noisy(self) -> bool:
        return bool(np.any(self.noise_position > 0) or np.any(self.noise_attitude > 0)
                    or np.any(self.noise_twist > 0))

    @property
    def saturated(self) -> bool:
        return bool(np.any(self.u_limit > 0))

    @property
    def active(self) -> bool:
        """Anything but the ideal plant: the measured state or the applied wrench can differ."""
        return self.noisy or self.saturated or self.input_delay_steps > 0 or self.output_delay_steps > 0


def noise_key(seed: int, agent_id: int) -> np.ndarray:
    """The Philox key of agent ``agent_id``'s noise stream: SeedSequence (seed, id, NOISE_STREAM)."""
    return np.random.SeedSequence([int(seed), int(agent_id), NOISE_STREAM]).generate_state(2, np.uint64)


def noise_draws(key: np.ndarray, k: int) -> np.ndarray:
    """The 12 standard normals of step ``k`` of one stream: a pure function of (key, k).

    Philox4x64 is counter based: step k's generator starts at counter (0, k, 0, 0), and a step's
    draws advance only the first word (far below 2^64 per step), so steps never share numbers.
    """
    bg = np.random.Philox(key=key, counter=np.array([0, int(k), 0, 0], dtype=np.uint64))
    return np.random.Generator(bg).standard_normal(NOISE_WIDTH)


class NoiseStream:
    """:func:`noise_draws` of one agent, faster: one Philox generator whose counter is set per step
    (3.7 us a step instead of 12 us for a new generator; the same numbers, test_realism checks)."""

    def __init__(self, key: np.ndarray):
        self.key = np.asarray(key, dtype=np.uint64)
        self.bg = np.random.Philox(key=self.key)
        self.gen = np.random.Generator(self.bg)

    def draws(self, k: int) -> np.ndarray:
        self.bg.state = {'bit_generator': 'Philox',
                         'state': {'counter': np.array([0, int(k), 0, 0], dtype=np.uint64), 'key': self.key},
                         'buffer': np.zeros(4, dtype=np.uint64), 'buffer_pos': 4, 'has_uint32': 0, 'uinteger': 0}
        return self.gen.standard_normal(NOISE_WIDTH)


def exp_rotations(w, backend: str = 'auto'):
    """exp(w^) of B rotation vectors (B, 3) -> (B, 3, 3): exp_so3, or per vector its compiled twin
    (the rotation block of exp_se3_into, same closed form; test_realism checks they agree)."""
    if not compiled(backend):
        return exp_so3(w)
    out, xi, g = np.empty((len(w), 3, 3)), np.zeros(6), np.zeros((4, 4))
    for b, wb in enumerate(w):
        xi[:3] = wb
        exp_se3_into(xi, g)
        out[b] = g[:3, :3]
    return out


def perturb(g, xi, z, spec: RealismSpec, backend: str = 'auto', attitude: bool | None = None):
    """(g_m, xi_m) of eq. r-noise from the standard normals ``z`` (B, 12); g (B, 4, 4), xi (B, 6).
    ``attitude``: whether any attitude std is > 0 (None: look)."""
    g_m = np.array(g, dtype=float)
    if np.any(spec.noise_attitude > 0) if attitude is None else attitude:
        g_m[:, :3, :3] = g_m[:, :3, :3] @ exp_rotations(spec.noise_attitude * z[:, 3:6], backend)   # R exp(n_R^)
    g_m[:, :3, 3] += spec.noise_position * z[:, 0:3]                                # p + n_p (world)
    return g_m, np.asarray(xi, dtype=float) + spec.noise_twist * z[:, 6:12]


class PlantRealism:
    """The measured state and the applied wrench of B agents, step by step (see the module text).

    ``measure(k, g, xi)`` once per step k (in order; the same k again returns the same state) with
    the true state of step k; ``apply(u)`` once per step with the commanded wrenches of that step,
    returns the wrenches to integrate with. Inactive: both return their inputs themselves.
    """

    def __init__(self, spec: RealismSpec, seed: int, ids, seeds=None):
        self.spec = spec
        self.ids = list(ids)
        self.active = spec.active
        # agent ids[j]'s noise is stream (seeds[j], ids[j]); ``seeds`` (one per agent, default all ``seed``):
        # the agents of several runs of one spec in one object (geonn_ros.batch)
        seeds = [seed] * len(self.ids) if seeds is None else list(seeds)
        self.streams = [NoiseStream(noise_key(s, i)) for s, i in zip(seeds, self.ids)] if spec.noisy else None
        self.limit = np.where(spec.u_limit > 0, spec.u_limit, np.inf)
        self.saturated = spec.saturated                                  # the spec's flags, once
        self.attitude = bool(np.any(spec.noise_attitude > 0))
        n = len(self.ids)
        self._states = deque(maxlen=spec.output_delay_steps + 1)        # true states of steps k - d_out .. k
        self._wrenches = deque(np.zeros((n, 6)) for _ in range(spec.input_delay_steps))
        self._rt_wrenches: deque = deque()                               # real time: (t_ns, u held from then)
        self._last = None                                                # (k, g_m, xi_m) of the last measure

    def draws(self, k: int) -> np.ndarray:
        """(B, 12) standard normals of step k, one row per agent."""
        return np.stack([s.draws(k) for s in self.streams])

    def measure(self, k: int, g, xi):
        """The measured (g_m, xi_m) at step k from the true state (g, xi) of step k (eqs. r-delay-out, r-noise)."""
        if not self.active:
            return g, xi
        if self._last is not None and self._last[0] == k:
            return self._last[1], self._last[2]
        self._states.append((np.array(g, dtype=float), np.array(xi, dtype=float)))
        g_m, xi_m = self._states[0]                                      # step max(k - d_out, 0)
        if self.streams is not None:
            g_m, xi_m = perturb(g_m, xi_m, self.draws(k), self.spec, attitude=self.attitude)
        self._last = (k, g_m, xi_m)
        return g_m, xi_m

    def saturate(self, u):
        """eq. r-sat: clip per axis to u_limit (0: unlimited); the fault efficiency acts after this."""
        return np.clip(u, -self.limit, self.limit) if self.saturated else u

    def apply(self, u):
        """The wrenches applied over this step: those commanded d_in steps ago, saturated (eqs. r-delay-in, r-sat)."""
        if not self.active:
            return u
        u = np.array(u, dtype=float)                                     # the caller may reuse its buffer
        if self.spec.input_delay_steps:
            self._wrenches.append(u)
            u = self._wrenches.popleft()
        return self.saturate(u)

    def apply_at(self, t_ns: int, u, delay_ns: int):
        """Real time: the wrenches applied at plant time ``t_ns`` when ``u`` is what the hold gives now:
        the hold's value of ``delay_ns`` earlier (zero before that), saturated."""
        if not self.active:
            return u
        u = np.array(u, dtype=float)
        if self.spec.input_delay_steps:
            q = self._rt_wrenches
            q.append((int(t_ns), u))
            due = t_ns - delay_ns
            while len(q) > 1 and q[1][0] <= due:
                q.popleft()
            u = q[0][1] if q[0][0] <= due else np.zeros_like(u)
        return self.saturate(u)


__all__ = ['RealismSpec', 'PlantRealism', 'NoiseStream', 'noise_draws', 'noise_key', 'perturb', 'NOISE_STREAM']
