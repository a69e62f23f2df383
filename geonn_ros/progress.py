"""A progress bar on stderr for long runs (shown only once a run has taken a few seconds)."""
from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, stream=None, delay_s: float = 2.0, enabled: bool = True):
        self.label, self.stream, self.delay_s, self.enabled = label, stream or sys.stderr, delay_s, enabled
        self.t0 = time.monotonic()
        self.tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self.last_pct = -1
        self.shown = False

    def __call__(self, fraction: float):
        if not self.enabled:
            return
        elapsed = time.monotonic() - self.t0
        if elapsed < self.delay_s and fraction < 1.0:
            return
        pct = int(fraction * 100)
        step = 1 if self.tty else 25
        if pct // step == self.last_pct // step and fraction < 1.0:
            return
        if fraction >= 1.0 and not self.shown:
            return
        self.last_pct = pct
        self.shown = True
        eta = elapsed / fraction - elapsed if fraction > 0 else float('nan')
        bar = '#' * (pct // 4) + '.' * (25 - pct // 4)
        line = f'{self.label} [{bar}] {pct:3d}% {elapsed:6.1f}s elapsed, ~{eta:5.1f}s left'
        if self.tty:
            self.stream.write('\r' + line + ('\n' if fraction >= 1.0 else ''))
        else:
            self.stream.write(line + '\n')
        self.stream.flush()
