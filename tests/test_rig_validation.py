"""What the rig accepts it can render: random in-range profiles that pass `validate`, random lever states, the
renderer, the rig's safety layer and the DBC encoder, as the loop runs them (no processes)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from physics import MODEL_PARAMS
from physics.errors import ProfileError
from profiles import resolve_profile
from profiles.model import SECTION_SETS
from profiles.stability import validate
from runtime.can_codec import COMMAND_SET, DRIVE, HOST, ActuatorCodec
from runtime.config import load_config
from runtime.dbc import protocol_limits
from runtime.safety import OutputStage

TICKS = 150
TRAVEL_M = 0.1
MAX_SPEED_M_S = protocol_limits().max_velocity_m_s  # the largest feedback velocity the DBC carries


@pytest.fixture(scope="module")
def behavioural_renderer():
    from physics.render import compile_renderer

    return compile_renderer("behavioural")


def _specs(kind: str):
    # the step stays the stock one here: every other step compiles the stability check anew (seconds each)
    limits = [s for s in SECTION_SETS["limits"] if s.name != "limits.model_step"]
    return [*MODEL_PARAMS[kind], *SECTION_SETS["gate"], *limits, *SECTION_SETS["operating"]]


@st.composite
def corner_updates(draw, kind: str) -> dict[str, object]:
    """Up to four values of a stock profile moved to a corner of their range or anywhere in it."""
    out: dict[str, object] = {}
    for spec in draw(st.lists(st.sampled_from(_specs(kind)), min_size=1, max_size=4, unique_by=lambda s: s.name)):
        v = draw(st.sampled_from([spec.lower, spec.upper]) | st.floats(spec.lower, spec.upper))
        v = float(round(v)) if spec.integer else v
        out[spec.name] = [v] * spec.shape[0] if spec.shape else v
    return out


LEVERS = st.lists(
    st.tuples(
        st.floats(-TRAVEL_M, TRAVEL_M),
        st.floats(-TRAVEL_M, TRAVEL_M),
        st.sampled_from([-MAX_SPEED_M_S, MAX_SPEED_M_S]) | st.floats(-MAX_SPEED_M_S, MAX_SPEED_M_S),
        st.floats(-MAX_SPEED_M_S, MAX_SPEED_M_S),
    ),
    min_size=2,
    max_size=8,
)


def _render_and_encode(renderer, profile, levers) -> None:
    """`TICKS` ticks through the renderer, the output stage at full scale and the host's encoder; the lever jumps
    between the given states and moves with its velocity in between. Fails on a non-finite or unencodable command."""
    cfg = load_config()
    stage = OutputStage(cfg.axis_limits())
    stage.safety.set_profile_limits(
        float(profile.limits["limits.max_force"]), float(profile.limits["limits.max_stiffness"])
    )
    stage.ramp.to(1.0, 0.0)
    host, drive = ActuatorCodec(HOST), ActuatorCodec(DRIVE)
    packed = renderer.pack(profile)
    state = renderer.initial_state(packed)
    lever = np.array(levers[0], dtype=np.float64)
    stage.reset(lever)
    stage.ramp.to(1.0, 0.0)
    for k in range(TICKS):
        if k % (TICKS // len(levers)) == 0:
            lever = np.array(levers[min(len(levers) - 1, k * len(levers) // TICKS)], dtype=np.float64)
        else:
            lever[:2] = np.clip(lever[:2] + lever[2:] * 1e-3, -TRAVEL_M, TRAVEL_M)
        state, law, _ = renderer.tick(packed, state, lever)
        command = stage.render(law, None, lever, 1e-3)
        assert command is not None, f"non-finite model output at tick {k}, lever {lever.tolist()}"
        values = {
            COMMAND_SET[0]: dict(
                zip(("Force", "Stiffness", "RefPosition"), command[0, [0, 1, 3]].tolist(), strict=True)
            ),
            COMMAND_SET[1]: dict(
                zip(("Force", "Stiffness", "RefPosition"), command[1, [0, 1, 3]].tolist(), strict=True)
            ),
            COMMAND_SET[2]: {
                "Damping_Shift": float(command[0, 2]),
                "RefVelocity_Shift": float(command[0, 4]),
                "Damping_Select": float(command[1, 2]),
                "RefVelocity_Select": float(command[1, 4]),
            },
        }
        frames = [drive.decode(frame) for frame in host.encode_set(values)]  # raises ProtocolError: a fault
        assert all(f is not None for f in frames), drive.bad_frames


def _accepted(kind: str, updates: dict[str, object]):
    base = resolve_profile("fwd-midsize" if kind == "physical" else "crisp-sport")
    try:
        profile = base.with_values(updates)
        validate(profile)
    except ProfileError:
        return None
    return profile


PROPERTY = settings(deadline=None, database=None, suppress_health_check=list(HealthCheck))


@settings(PROPERTY, max_examples=25)
@given(updates=corner_updates("behavioural"), levers=LEVERS)
def test_accepted_behavioural_profiles_render_finite_encodable_commands(behavioural_renderer, updates, levers):
    profile = _accepted("behavioural", updates)
    assume(profile is not None)  # only accepted profiles count as examples
    _render_and_encode(behavioural_renderer, profile, levers)


@pytest.mark.slow
@settings(PROPERTY, max_examples=15)
@given(updates=corner_updates("physical"), levers=LEVERS)
def test_accepted_physical_profiles_render_finite_encodable_commands(physical_renderer, updates, levers):
    profile = _accepted("physical", updates)
    assume(profile is not None)
    _render_and_encode(physical_renderer, profile, levers)


def test_the_lever_at_the_largest_feedback_speed_is_encodable(physical_renderer):
    # The largest feedback speed is one the command's reference cannot carry: it is saturated, not a fault.
    _render_and_encode(
        physical_renderer,
        resolve_profile("fwd-midsize"),
        [(0.0, 0.0, MAX_SPEED_M_S, -MAX_SPEED_M_S), (0.05, 0.0, -MAX_SPEED_M_S, 0.0)],
    )
