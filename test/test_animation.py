"""`report --animation`: the formation flying as a GIF (geonn_ros/animation.py), on made-up series."""
from __future__ import annotations

import numpy as np
from PIL import Image

from geonn_ros.animation import FPS, MAX_FRAMES, frame_times, write_gif
from geonn_ros.report import AgentSeries, RunData, color


def test_frame_times_follow_sim_time_and_cap_the_count():
    t = frame_times(3.0)
    assert len(t) == 31 and t[0] == 0.0 and np.allclose(np.diff(t), 1.0 / FPS)
    long = frame_times(600.0)                                  # a 10 min run: sampled more sparsely
    assert len(long) <= MAX_FRAMES and long[-1] <= 600.0 and long[-1] > 590.0
    assert len(frame_times(0.0)) == 1


def _run(duration: float, fault_at: float) -> RunData:
    t = np.arange(0.0, duration + 1e-9, 0.01)
    agents = {}
    for i in (1, 2):
        s = AgentSeries()
        for tk in t:
            p = np.array([tk, i * 2.0 + 0.1 * np.sin(tk), 0.5 * i])
            s.t.append(tk)
            s.p.append(p)
            s.p_d.append(p + 0.05)
            s.x_axis.append(np.array([1.0, 0.0, 0.0]))
            s.truth_t.append(tk)
            s.efficiency.append(np.full(6, 0.2 if (i == 2 and tk >= fault_at) else 1.0))
        agents[i] = s
    return RunData('made-up', 'nn', {}, agents, list(t), [0.0] * len(t), {1: np.zeros(3), 2: np.zeros(3)},
                   [], [np.array([tk, 0.0, 0.0]) for tk in t])


def test_the_gif_has_one_frame_per_tenth_of_a_second_and_is_small(tmp_path):
    run = _run(1.0, fault_at=0.5)                # 11 frames (3D frames cost ~0.3 s each here)
    n = write_gif(run, tmp_path / 'f.gif', color)
    assert n == len(frame_times(1.0)) == 11
    im = Image.open(tmp_path / 'f.gif')
    assert im.n_frames == n and im.size[0] >= 300
    assert (tmp_path / 'f.gif').stat().st_size < 2_000_000
    first = np.asarray(im.convert('RGB'))
    im.seek(n - 1)
    assert not np.array_equal(first, np.asarray(im.convert('RGB')))       # the bodies moved


def test_nothing_to_draw_writes_nothing(tmp_path):
    empty = RunData('x', 'nn', {}, {1: AgentSeries()}, [], [], {1: np.zeros(3)})
    assert write_gif(empty, tmp_path / 'f.gif', color) == 0 and not (tmp_path / 'f.gif').exists()
