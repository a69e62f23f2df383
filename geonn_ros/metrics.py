"""Tracking metrics shared by `geonn-ros sim`, `geonn-ros run` and `geonn-ros report`.

Fed one sample per control step with the poses and twists as the controllers saw them.
"""
from __future__ import annotations

import math

import numpy as np

from . import fast
from .backend import compiled
from .controller import error_rows, tracking_errors
from .groups import SE3
from .groups.se3 import Ad_se3, inv_se3


class Formation:
    """Agent references from the leader: g_bar_l = g0 g_bar_l0, xi_bar_l = Ad_{g_bar_l0^-1} xi0,
    dxi_bar_l = Ad_{g_bar_l0^-1} dxi0 (docs/DESIGN.md section 5.3). ``offsets`` (B, 4, 4)."""

    def __init__(self, offsets):
        self.offsets = np.asarray(offsets, dtype=float)
        self.Ad_inv = Ad_se3(inv_se3(self.offsets))

    def desired(self, g0, xi0, dxi0, backend='auto'):
        """g0 (4, 4) or (1, 4, 4), xi0 and dxi0 (6,) or (1, 6) -> per-agent g_d, xi_d, dxi_d."""
        g0 = np.reshape(np.asarray(g0, dtype=float), (4, 4))
        xi0, dxi0 = np.reshape(np.asarray(xi0, dtype=float), 6), np.reshape(np.asarray(dxi0, dtype=float), 6)
        if compiled(backend):
            B = self.offsets.shape[0]
            g_d, xi_d, dxi_d = np.empty((B, 4, 4)), np.empty((B, 6)), np.empty((B, 6))
            fast.formation_desired(np.ascontiguousarray(g0), np.ascontiguousarray(xi0), np.ascontiguousarray(dxi0),
                                   self.offsets, self.Ad_inv, g_d, xi_d, dxi_d)
            return g_d, xi_d, dxi_d
        return g0 @ self.offsets, self.Ad_inv @ xi0, self.Ad_inv @ dxi0


def error_norms(g, xi, g_d, xi_d, backend='auto'):
    """Per-agent |p~| [m], rotation angle of R~ [rad], |v~| [m/s] of (g~, xi~)."""
    if compiled(backend):
        out = np.empty((g.shape[0], 3))
        c = np.ascontiguousarray
        fast.error_norms_into(c(g, float), c(xi, float), c(g_d, float), c(xi_d, float), out)
        return out[:, 0], out[:, 1], out[:, 2]
    rows = error_rows(SE3, *tracking_errors(SE3, g, xi, g_d, xi_d))
    return rows[:, fast.ERR_POS], rows[:, fast.ERR_ROT], rows[:, fast.ERR_VEL]


class MetricsAccumulator:
    """Running settled-window statistics, O(agents) memory however long the run."""

    def __init__(self, agent_ids, settle_time: float, diverge_pos_err: float = 1e3):
        B = len(agent_ids)
        self.ids = list(agent_ids)
        self.settle_time = settle_time
        self.diverge_pos_err = diverge_pos_err
        self.pos_max = np.zeros(B)
        self.pos_sq = np.zeros(B)
        self.rot_max = np.zeros(B)
        self.vel_sq = np.zeros(B)
        self.u_max = np.zeros(B)
        self.n_settled = 0
        self.n = 0
        self.diverged = np.zeros(B, bool)

    def update(self, t, g, xi, g_d, xi_d, u, backend='auto', errors=None):
        """Add one sample from the poses and twists the controllers saw; True while none diverged.

        ``errors``: the controller's tracking-error rows of this very sample (its ``errors``,
        controller.error_rows, computed on these g, xi, g_d, xi_d): read, not computed again."""
        if errors is not None:
            if compiled(backend):
                self.n += 1
                self.n_settled += fast.accumulate_metrics(
                    float(t), self.settle_time, self.diverge_pos_err, errors, np.ascontiguousarray(u, float),
                    self.pos_max, self.pos_sq, self.rot_max, self.vel_sq, self.u_max, self.diverged)
                return not bool(self.diverged.any())
            return self.update_norms(t, errors[:, fast.ERR_POS], errors[:, fast.ERR_ROT], errors[:, fast.ERR_VEL], u)
        if compiled(backend):
            c = np.ascontiguousarray
            norms = np.empty((len(self.ids), 3))
            fast.error_norms_into(c(g, float), c(xi, float), c(g_d, float), c(xi_d, float), norms)
            self.n += 1
            self.n_settled += fast.accumulate_metrics(
                float(t), self.settle_time, self.diverge_pos_err, norms, c(u, float), self.pos_max, self.pos_sq,
                self.rot_max, self.vel_sq, self.u_max, self.diverged)
            return not bool(self.diverged.any())
        pos, rot, vel = error_norms(g, xi, g_d, xi_d, backend='numpy')
        return self.update_norms(t, pos, rot, vel, u)

    def update_norms(self, t, pos, rot, vel, u):
        """Add one sample; returns True while no agent has diverged."""
        bad = ~(np.isfinite(pos) & np.isfinite(vel) & np.all(np.isfinite(u), axis=-1)) | (pos > self.diverge_pos_err)
        self.diverged |= bad
        self.n += 1
        with np.errstate(invalid='ignore'):
            self.u_max = np.fmax(self.u_max, np.max(np.abs(u), axis=-1))
            if t >= self.settle_time - 1e-12:
                self.n_settled += 1
                self.pos_max = np.fmax(self.pos_max, pos)
                self.rot_max = np.fmax(self.rot_max, rot)
                self.pos_sq = self.pos_sq + np.where(np.isfinite(pos), pos, np.inf) ** 2
                self.vel_sq = self.vel_sq + np.where(np.isfinite(vel), vel, np.inf) ** 2
        return not bool(self.diverged.any())

    def agents(self):
        """The per-agent part of the `--json` object, docs/DESIGN.md section 8 (non-finite values become null)."""
        k = max(self.n_settled, 1)

        def num(x):
            x = float(x)
            return x if math.isfinite(x) else None
        out = []
        for i, aid in enumerate(self.ids):
            settled = self.n_settled > 0
            out.append({
                'id': int(aid),
                'pos_err_max_settled': num(self.pos_max[i]) if settled else None,
                'pos_err_rms_settled': num(math.sqrt(self.pos_sq[i] / k)) if settled else None,
                'rot_err_max_settled': num(self.rot_max[i]) if settled else None,
                'vel_err_rms_settled': num(math.sqrt(self.vel_sq[i] / k)) if settled else None,
                'u_max': num(self.u_max[i]),
                'diverged': bool(self.diverged[i]),
            })
        return out
