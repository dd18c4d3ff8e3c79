"""One renderer for every model kind: a compiled rig tick `(params, state, lever) -> (state, command, signals)`.

A tick advances the model by `tick_s` (default 1 ms) in fixed sub-steps of the profile's `limits.model_step`,
with the lever moving linearly from its measured state. The command renders, at the measured state, the
opposite of the hand force, plus the local impedance the drive applies at its own faster rate until the
next tick: stiffness and damping are `jax.jacfwd` of the hand force with respect to the lever position and
velocity (clamped to `[0, limits.max_stiffness]` and `>= 0`), so stiff features (end stops, gate walls,
detent flanks) are rendered by the drive, not by the 1 kHz loop.

Everything a tick needs travels as one flat float64 vector (`pack`), so a new profile or parameter set of
a compiled kind is only new data: no compilation in the loop, ever.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import jaxconfig  # noqa: F401  (float64)
from .gate_params import GATE_PARAMS
from .operating_params import LIMITS_PARAMS, OPERATING_PARAMS
from .params import ParamSet
from .registry import REGISTRY

COMMAND_COLUMNS = ("force_N", "stiffness_N_per_m", "damping_Ns_per_m", "ref_position_m", "ref_velocity_m_s")


class Renderer:
    """The compiled tick of one model kind. Build with `compile_renderer(kind)`."""

    def __init__(self, kind: str, tick_s: float = 1.0e-3):
        self.kind = kind
        self.tick_s = float(tick_s)
        entry = REGISTRY[kind]
        self.model = entry.load()
        self.sets: tuple[ParamSet, ...] = (entry.params, GATE_PARAMS, OPERATING_PARAMS, LIMITS_PARAMS)
        self.param_size = sum(s.packed_size for s in self.sets)
        self.state_size = self.model.rig_state_size
        self.signal_names = tuple(self.model.rig_signal_names)
        self._tick = jax.jit(self._tick_impl)
        self._init = jax.jit(self._init_impl)

    # --- data --------------------------------------------------------------------------------------
    def pack(self, profile) -> np.ndarray:
        """A profile of this kind as the flat vector the tick reads, float64 (param_size,)."""
        if profile.kind != self.kind:
            raise ValueError(f"a {profile.kind} profile cannot be packed for the {self.kind} renderer")
        parts = (profile.parameters, profile.gate, profile.operating, profile.limits)
        return np.concatenate([s.pack(v) for s, v in zip(self.sets, parts, strict=True)])

    def knob_mass(self, packed: np.ndarray) -> float:
        """The knob mass the drive renders for this packed vector, kg (numpy only: safe inside the loop)."""
        return float(self.sets[0].unpack(np.asarray(packed))[self.model.knob_mass_param])

    def _unpack(self, packed):
        out, i = [], 0
        for s in self.sets:
            out.append(s.unpack(packed[i : i + s.packed_size]))
            i += s.packed_size
        return out

    # --- compiled functions --------------------------------------------------------------------------
    def _init_impl(self, packed):
        p, gate, operating, _ = self._unpack(packed)
        return self.model.rig_initial_state(p, gate, operating)

    def _tick_impl(self, packed, state, lever):
        # The whole tick runs as the body of a loop whose one iteration the compiler cannot see through. XLA's
        # CPU runtime compiles such a loop into a single function (physics/jaxconfig.py); the same operations at
        # the top level are many separate kernels, each handed to its executor's thread pool, which costs more
        # than the tick itself (docs/performance.md, Physics). The inputs travel through the loop's carry behind
        # an optimization barrier, so that nothing is hoisted out of the loop again; inside, the tick is the same
        # computation as written.
        once = (packed[0] == packed[0]).astype(jnp.int32)  # 1; 0 for a NaN parameter: then NaN out, a fault

        def whole_tick(_, carry):
            inputs, _, _ = carry
            packed, state, lever = inputs = jax.lax.optimization_barrier(inputs)
            return (inputs, *self._tick_body(packed, state, lever))

        out0 = jnp.full(10 + len(self.signal_names), jnp.nan)
        _, state, out = jax.lax.fori_loop(0, once, whole_tick, ((packed, state, lever), state, out0))
        return state, out

    def _tick_body(self, packed, state, lever):
        """One tick: (packed (param_size,), state (state_size,), lever (4,)) -> (state, command and signals)."""
        p, gate, operating, limits = self._unpack(packed)
        p = self.model.prepare(p)
        n_sub = jnp.maximum(jnp.round(self.tick_s / limits["limits.model_step"]), 1.0)
        dt = self.tick_s / n_sub

        def hand_at(lv):
            _, hand, _ = self.model.rig_step(p, gate, operating, state, lv, dt)
            return hand

        hand0 = hand_at(lever)
        jac = jax.jacfwd(hand_at)(lever)  # (2, 4): d hand / d [x, y, vx, vy]
        stiffness = jnp.clip(jnp.stack([jac[0, 0], jac[1, 1]]), 0.0, limits["limits.max_stiffness"])
        damping = jnp.maximum(jnp.stack([jac[0, 2], jac[1, 3]]), 0.0)
        max_force = limits["limits.max_force"]
        force = jnp.clip(-hand0, -max_force, max_force)
        command = jnp.stack([force, stiffness, damping, lever[:2], lever[2:]], axis=1)

        def sub(i, carry):
            s, _ = carry
            lv = lever.at[:2].add(lever[2:] * (i * dt))
            s, _, sig = self.model.rig_step(p, gate, operating, s, lv, dt)
            return s, jnp.stack([sig[name] for name in self.signal_names])

        zero_sig = jnp.zeros(len(self.signal_names))
        state, signals = jax.lax.fori_loop(0, n_sub.astype(jnp.int32), sub, (state, zero_sig))
        # The command and the signals as one flat output: a single transfer to the host per tick.
        return state, jnp.concatenate([command.reshape(-1), signals])

    # --- public API ----------------------------------------------------------------------------------
    def initial_state(self, packed: np.ndarray) -> np.ndarray:
        """The rig's state at start for a packed vector: (state_size,) float64."""
        return np.asarray(self._init(jnp.asarray(packed)))

    def tick(
        self, packed: np.ndarray, state: np.ndarray, lever: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one tick. lever (4,) = [x, y, vx, vy]; returns (state, command (2, 5), signals), numpy views.

        Numpy arguments go straight to the compiled function (its fast path); the command and the signals come
        back as views of one output buffer.
        """
        state, out = self._tick(packed, state, lever)
        out = np.asarray(out)
        return np.asarray(state), out[:10].reshape(2, 5), out[10:]

    def default_packed(self) -> np.ndarray:
        """The kind's default parameters, gate, operating point and limits as a packed vector (param_size,)."""
        return np.concatenate([s.pack(s.defaults()) for s in self.sets])

    def warm_up(self, profile=None) -> None:
        """Compile (or load from the cache) and run the tick once, on `profile` or on the kind's defaults."""
        packed = self.default_packed() if profile is None else self.pack(profile)
        state = self.initial_state(packed)
        self.tick(packed, state, np.zeros(4))


def compile_renderer(kind: str, tick_s: float = 1.0e-3, profile=None) -> Renderer:
    """A renderer of `kind`, compiled and warmed up once (seconds), on `profile` or on the kind's defaults."""
    renderer = Renderer(kind, tick_s)
    renderer.warm_up(profile)
    return renderer
