"""Idling in the motion builder: breathing (in the global pass), small weight shifts and smooth random
glances, the feet planted, standing or seated."""

from __future__ import annotations

import numpy as np

from scemos_jax.motion import FPS
from scemos_jax.synth.motion.core import _BuilderCore
from scemos_jax.synth.motion.kinematics import _keys, _left, _smooth


class _Idle(_BuilderCore):
    """Standing or sitting still."""

    def idle(self, seconds):
        rng = self.rng
        n = self.frames(seconds)
        tt = np.arange(1, n + 1) / FPS
        dur = n / FPS
        env = _smooth(tt / 0.6) * _smooth((dur - tt) / 0.6)
        # head: smooth random glances
        kt = np.arange(0.0, dur + 1.2, rng.uniform(0.9, 1.6))
        kv = rng.normal(0.0, 0.25, len(kt))
        kv[0] = 0.0
        head = float(self.last["head_yaw"]) * (1 - _smooth(tt / 0.5)) + _keys(kt, kv, tt) * env
        if self.seat is not None:
            self.emit(n, head_yaw=head, seated=np.ones(n))
            return n
        period = rng.uniform(2.5, 5.0)
        amp = rng.uniform(0.008, 0.03)
        phase = rng.uniform(0, 2 * np.pi)
        shift = amp * (np.sin(2 * np.pi * tt / period + phase) - np.sin(phase)) * env
        h = float(self.last["yaw"])
        self.emit(
            n,
            xz=np.asarray(self.last["xz"]) + _left(h) * shift[:, None],
            roll=float(self.last["roll"]) + shift,
            bend=float(self.last["bend"]) - shift,
            head_yaw=head,
        )
        return n
