"""The metrics summary every closed-loop command prints (`sim`, `run`): its table form."""
from __future__ import annotations

#: keys every summary `--json` object has (docs/DESIGN.md section 8; `run` adds more) and every agent entry
SUMMARY_KEYS = ('controller', 'duration', 'dt', 'seed', 'wall_s', 'realtime_factor', 'agents')
AGENT_SUMMARY_KEYS = ('id', 'pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled', 'vel_err_rms_settled',
              'u_max', 'diverged')
#: an agent's figures without its id: with plant realism, also its ``measured`` object (docs/DESIGN.md 5.8)
METRIC_KEYS = AGENT_SUMMARY_KEYS[1:]


def diverged_agents(summary: dict) -> list:
    """Ids of the agents whose closed loop diverged."""
    return [a['id'] for a in summary['agents'] if a.get('diverged')]


def format_table(summary: dict) -> str:
    lines = [f"controller {summary['controller']}  duration {summary['duration']} s  dt {summary['dt']} s  "
             f"seed {summary['seed']}  wall {summary['wall_s']} s  ({summary['realtime_factor']}x real time)",
             f"{'agent':>5} {'pos max [m]':>12} {'pos rms [m]':>12} {'rot max [rad]':>14} {'vel rms [m/s]':>14} "
             f"{'u max':>10} diverged"]

    def f(x):
        return f'{x:.4g}' if isinstance(x, float) else str(x)
    for a in summary['agents']:
        lines.append(f"{a['id']:>5} {f(a['pos_err_max_settled']):>12} {f(a['pos_err_rms_settled']):>12} "
                     f"{f(a['rot_err_max_settled']):>14} {f(a['vel_err_rms_settled']):>14} {f(a['u_max']):>10} "
                     f"{a['diverged']}")
    return '\n'.join(lines)
