"""The formation flying, as an animated GIF (``geonn-ros report --animation``): ``formation.gif``.

Drawn from what ``report`` already collects from the recording, on its plotted samples: each
agent's position and attitude (its body x axis as a short arrow) from ``/agent_<id>/pose``, its
desired slot ``g_d`` (the leader pose times the slot offset, eq. formation of the scenario), the
leader's position, and a trail of each agent's last ``TRAIL_S`` seconds. World frame (REP-103:
x forward, y left, z up), axes fixed over the whole run so the motion reads as motion.

Frames are taken every ``1 / fps`` seconds of sim time (at most ``MAX_FRAMES``, the step widened
for long runs) and written with Pillow's GIF writer at a small size, so a 30 s run is a few MB at
most. A faulted axis (efficiency below 1 on the plant's ground truth) turns the agent's marker
hollow while it lasts.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

#: [s] of sim time each agent's trail shows
TRAIL_S = 3.0
#: frames per second of the GIF, one frame per 1/FPS s of sim time (real-time playback)
FPS = 10
#: the most frames written (longer runs are sampled more sparsely, still played at FPS)
MAX_FRAMES = 300
#: figure size [inches] and dpi: 4.8 x 4.0 in at 80 dpi = 384 x 320 px
SIZE, DPI = (4.8, 4.0), 80


def frame_times(t_end: float, t_start: float = 0.0, fps: int = FPS, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """Sim times of the frames: every 1/fps s from t_start to t_end, widened to at most max_frames."""
    span = max(t_end - t_start, 0.0)
    step = max(1.0 / fps, span / max(max_frames - 1, 1))
    return t_start + np.arange(int(np.floor(span / step + 1e-9)) + 1) * step


def _at(t: np.ndarray, when: float) -> int:
    """Index of the last sample at or before ``when`` (0 before the first)."""
    return max(int(np.searchsorted(t, when, side='right')) - 1, 0)


def write_gif(run, path: Path, colors, fps: int = FPS) -> int:
    """Write ``path`` (GIF) from a report.RunData; returns the number of frames (0: nothing to draw)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    ids = [i for i in sorted(run.agents) if len(run.agents[i].t)]
    if not ids:
        return 0
    series = {i: run.agents[i] for i in ids}
    T = {i: np.asarray(series[i].t) for i in ids}
    P = {i: np.asarray(series[i].p) for i in ids}
    Pd = {i: np.asarray(series[i].p_d) for i in ids}
    X = {i: np.asarray(series[i].x_axis) for i in ids}
    lt, lp = np.asarray(run.leader_t), np.asarray(run.leader_p)
    everything = np.concatenate([*P.values(), *Pd.values()] + ([lp] if len(lp) else []))
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 0.5) * 1.1
    arrow = 0.12 * half
    times = frame_times(min(float(T[i][-1]) for i in ids), max(float(T[i][0]) for i in ids), fps)

    fig = plt.figure(figsize=SIZE, dpi=DPI)
    ax = fig.add_subplot(projection='3d')
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_xlabel('x [m]', fontsize=7)
    ax.set_ylabel('y [m]', fontsize=7)
    ax.set_zlabel('z [m]', fontsize=7)
    ax.tick_params(labelsize=6)
    title = ax.set_title('', fontsize=8)
    lead_dot, = ax.plot([], [], [], 'o', color='black', markersize=5, label='leader')
    dots, slots, trails, heads = {}, {}, {}, {}
    for i in ids:
        trails[i], = ax.plot([], [], [], '-', color=colors(i), linewidth=0.8, alpha=0.6)
        dots[i], = ax.plot([], [], [], 'o', color=colors(i), markersize=6, label=f'agent {i}')
        slots[i], = ax.plot([], [], [], 'x', color=colors(i), markersize=6)
        heads[i], = ax.plot([], [], [], '-', color=colors(i), linewidth=1.6)
    ax.legend(fontsize=6, loc='upper left')
    faulted = {i: (np.asarray(series[i].truth_t), np.asarray(series[i].efficiency)) for i in ids}

    def draw(t):
        for i in ids:
            k = _at(T[i], t)
            lo_k = _at(T[i], t - TRAIL_S)
            seg = P[i][lo_k:k + 1]
            trails[i].set_data_3d(seg[:, 0], seg[:, 1], seg[:, 2])
            p, d, x = P[i][k], Pd[i][k], X[i][k]
            dots[i].set_data_3d([p[0]], [p[1]], [p[2]])
            slots[i].set_data_3d([d[0]], [d[1]], [d[2]])
            tip = p + arrow * x
            heads[i].set_data_3d([p[0], tip[0]], [p[1], tip[1]], [p[2], tip[2]])
            ft, fe = faulted[i]
            hollow = len(ft) and float(np.min(fe[_at(ft, t)])) < 1.0
            dots[i].set_markerfacecolor('none' if hollow else colors(i))
        if len(lt):
            q = lp[_at(lt, t)]
            lead_dot.set_data_3d([q[0]], [q[1]], [q[2]])
        title.set_text(f'{run.controller or "nn"}: t = {t:5.1f} s  (x: slot, o hollow: actuator fault)')
        return []

    anim = FuncAnimation(fig, draw, frames=list(times), blit=False)
    anim.save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
    return len(times)
