"""A controller's gains changed while it runs (a ``gains`` event, geonn_ros/faults.py; docs/DESIGN.md
section 5.9): which gains each controller has, their ranges, and the change itself (eq. gains-event).

From the step the event applies at, the controller runs with the new gains and its learned state
(W_hat, V_hat, the nominal error g*, xi*, the estimators) carried on: the nominal gains kp, A
(eq. ideal-error-dynamicsm2; every controller), and for ``nn.variant`` robust and adaptive k_d, k_w,
lam, rediscretized at the control period as the constructor does (eqs. r-h, r2-h). The laws' math
is theirs; this module only replaces their gains and the records derived from them. No ROS import.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .controller import NNController, NominalGains, nominal_law
from .faults import FaultError

#: the scenario key (its FLOAT_RANGES / VECTOR_RANGES range) of each gain; k_d, k_w, lam: nn.<variant>.*
SCENARIO_KEY = {'kp': 'gains.kp', 'A_diag': 'gains.A_diag'}
VARIANT_GAINS = ('k_d', 'k_w', 'lam')


def _variant(ctrl):
    """'robust' / 'adaptive', or None for the other controllers."""
    from .adaptive import AdaptiveNNController
    from .robust import RobustNNController
    if isinstance(ctrl, RobustNNController):
        return 'robust'
    if isinstance(ctrl, AdaptiveNNController):
        return 'adaptive'
    return None


def gain_names(ctrl) -> tuple:
    """The gains of ``ctrl`` a gains event may change."""
    return ('kp', 'A_diag') + (VARIANT_GAINS if _variant(ctrl) else ())


def check_gains(ctrl, gains) -> None:
    """FaultError with one reason if ``gains`` ((name, value), ...) names a gain ``ctrl`` does not have
    or a value outside the scenario's range for it."""
    from .scenario import FLOAT_RANGES, VECTOR_RANGES
    variant = _variant(ctrl)
    have = gain_names(ctrl)
    for name, v in gains:
        if name not in have:
            kind = getattr(ctrl, 'name', '')
            what = (f'nn.variant {variant}' if variant else 'nn.variant paper' if kind == 'nn'
                    else f'the {kind} controller')
            raise FaultError(name, f'is not a gain of {what} (its gains: {", ".join(have)})')
        key = SCENARIO_KEY.get(name, f'nn.{variant}.{name}')
        lo, hi = (VECTOR_RANGES if name == 'A_diag' else FLOAT_RANGES)[key]
        for x in (v if isinstance(v, tuple) else (v,)):
            if not lo <= x <= hi:
                raise FaultError(name, f'= {x:g} is outside [{lo:g}, {hi:g}] ({key})')


def apply_gains(ctrl, gains) -> None:
    """Run ``ctrl`` with ``gains`` from its next step on (its state carried on); FaultError as
    :func:`check_gains` says."""
    check_gains(ctrl, gains)
    g = dict(gains)
    if 'kp' in g or 'A_diag' in g:
        old = ctrl.gains
        ctrl.gains = NominalGains(g.get('kp', old.kp), np.diag(g['A_diag']) if 'A_diag' in g else old.A)
        if isinstance(ctrl, NNController):
            ctrl.A_inv = np.linalg.inv(ctrl.gains.A)              # eq. gradwg1's A^-1
        if getattr(ctrl, '_law', None) is not None:
            ctrl._law = nominal_law(ctrl.gains, ctrl.err_fn)       # the compiled kernels' record
    own = {k: g[k] for k in VARIANT_GAINS if k in g}
    if own:
        ctrl.set_params(replace(ctrl.p, **own))      # rediscretized by the law itself (eqs. r-h, r2-h, r2-lt)


class GainSchedule:
    """The gains events of the agents ``ids`` of one controller object per agent (``ctrls``, in the
    order of ``ids``): :meth:`at` applies those due at a step's time, before the step."""

    def __init__(self, events, ids):
        from .faults import FaultSchedule
        self.ids = list(ids)
        self.schedule = FaultSchedule(events, self.ids, kinds=('gains',))

    def __bool__(self) -> bool:
        return bool(self.schedule)

    def check(self, ctrls) -> None:
        """FaultError naming the first event whose gains the agent's controller does not take."""
        for ev in self.schedule.events:
            check_gains(ctrls[self.ids.index(ev.agent)], ev.gains)

    def at(self, t: float, ctrls) -> list:
        due = self.schedule.due(t)
        for ev in due:
            apply_gains(ctrls[self.ids.index(ev.agent)], ev.gains)
        return due
