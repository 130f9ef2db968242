"""Tests only: make this Python process read its clocks as another host's would.

Put this directory first on ``PYTHONPATH`` and set ``SEASERVO_TEST_CLOCK`` to
``"mono=S,wall=W,wall_step=X@T"`` (any part may be left out): ``time.monotonic`` reads S s
more (another host's boot time), ``time.time`` W s more (its wall clock off), and X s more
again from the moment the true wall clock passes T (Unix s: an NTP step mid-mission). The
``_ns`` variants follow. The machine's clock is never touched; a child process inherits the
variables, so a launcher and the services it starts read the same shifted clocks, as the
processes of one host do. Python imports this module at start-up (``site``), before any
code of the process reads a clock.
"""

from __future__ import annotations

import os
import time


def _install(spec: str) -> None:
    parts = dict(p.split("=", 1) for p in spec.split(",") if p.strip())
    mono = float(parts.get("mono", 0.0))
    wall = float(parts.get("wall", 0.0))
    step, _, at = parts.get("wall_step", "0@0").partition("@")
    step_s, step_at = float(step), float(at or 0.0)
    real_mono, real_mono_ns = time.monotonic, time.monotonic_ns
    real_time, real_time_ns = time.time, time.time_ns

    def shifted_wall() -> float:
        t = real_time()
        return t + wall + (step_s if step_s and t >= step_at else 0.0)

    time.monotonic = lambda: real_mono() + mono
    time.monotonic_ns = lambda: real_mono_ns() + round(mono * 1e9)
    time.time = shifted_wall
    time.time_ns = lambda: round(shifted_wall() * 1e9)
    del real_time_ns


_SPEC = os.environ.get("SEASERVO_TEST_CLOCK", "")
if _SPEC:
    _install(_SPEC)
