"""Composition a_t = clip(a-bar_t + B * M * u_t): mask, bounds, clips, exact extremes, smoothing."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from parts_cli.catalogue import STANDARD_PRIMITIVES, TaskSpec, arm_actions
from parts_cli.contract.models import Contract
from parts_cli.rollout.composition import (
    ResidualSmoother,
    action_layout,
    compose_command,
    is_finite,
)

SPEC = TaskSpec(
    name="two_arm",
    description="composition tests",
    arms=("left", "right"),
    signals=(),
    actions=arm_actions("left") + arm_actions("right"),
    primitives=STANDARD_PRIMITIVES,
)
MASK = ["right.x", "right.z", "right.gripper"]
BOUNDS = {"right.x": 0.02, "right.z": 0.01, "right.gripper": 0.5}
CLIP = {"right.z": (0.05, 0.3), "right.gripper": (0.0, 1.0)}


def contract(smoothing: float = 0.0) -> Contract:
    return Contract.model_validate(
        {
            "name": "c",
            "task": "two_arm",
            "subtask": "grasp",
            "arm": "right",
            "entry": {"when": "1 > 0"},
            "action": {"mask": MASK, "bounds": BOUNDS, "clip": CLIP, "smoothing": smoothing},
            "success": {"postcondition": "1 > 0"},
            "budget": {"max_s": 1.0},
        }
    )


LAYOUT = action_layout(contract(), SPEC)
MASKED = [SPEC.action_index(name) for name in MASK]
UNMASKED = [i for i in range(len(SPEC.actions)) if i not in MASKED]
LOW = np.array([c.low for c in SPEC.actions])
HIGH = np.array([c.high for c in SPEC.actions])

base_actions = arrays(np.float32, (10,), elements=st.floats(-0.5, 0.5, width=32))
residual_rows = arrays(
    np.float32, (3,), elements=st.floats(-1.0, 1.0, width=32, allow_subnormal=False)
)


@settings(max_examples=300, deadline=None)
@given(base=base_actions, row=residual_rows)
def test_residual_never_moves_unmasked_coordinates_nor_exceeds_bounds_or_clips(
    base: np.ndarray, row: np.ndarray
) -> None:
    command = compose_command(base, row, LAYOUT)
    assert command.dtype == base.dtype
    assert command[UNMASKED].tobytes() == base[UNMASKED].tobytes()  # bit for bit
    # The correction relative to the constrained base C(a-bar) never exceeds B (the clip is
    # 1-Lipschitz); where a-bar itself lies inside the clip range, that is a-bar itself.
    clipped_base = np.clip(base[MASKED].astype(np.float64), LAYOUT.clip_low, LAYOUT.clip_high)
    delta = command[MASKED].astype(np.float64) - clipped_base
    assert np.all(np.abs(delta) <= LAYOUT.bounds + 1e-6)
    assert np.all(command[MASKED] >= LAYOUT.clip_low - 1e-6)
    assert np.all(command[MASKED] <= LAYOUT.clip_high + 1e-6)


@settings(max_examples=200, deadline=None)
@given(base=base_actions, sign=st.sampled_from([-1.0, 1.0]))
def test_full_scale_residual_reaches_exactly_the_bound_where_the_clip_allows(
    base: np.ndarray, sign: float
) -> None:
    base = base.astype(np.float64)
    command = compose_command(base, np.full(3, sign), LAYOUT)
    wanted = base[MASKED] + sign * LAYOUT.bounds
    inside = (wanted >= LAYOUT.clip_low) & (wanted <= LAYOUT.clip_high)
    assert np.array_equal(command[MASKED][inside], wanted[inside])
    clipped = np.clip(wanted, LAYOUT.clip_low, LAYOUT.clip_high)
    assert np.array_equal(command[MASKED], clipped)


@settings(max_examples=200, deadline=None)
@given(
    base=base_actions,
    row=arrays(np.float64, (3,), elements=st.floats(-1e6, 1e6, allow_subnormal=False)),
)
def test_a_residual_past_its_range_is_cut_to_the_bound(base: np.ndarray, row: np.ndarray) -> None:
    """compose_command does not trust its caller to keep u in [-1, 1]: u = 5 moves B, not 5 B."""
    command = compose_command(base, row, LAYOUT)
    assert np.array_equal(command, compose_command(base, np.clip(row, -1.0, 1.0), LAYOUT))


def test_an_infinite_residual_is_held_not_sent_at_the_bound() -> None:
    base = np.zeros(10, dtype=np.float32)
    command = compose_command(base, np.array([np.inf, 0.0, -np.inf]), LAYOUT)
    assert np.isnan(command[SPEC.action_index("right.x")]) and np.isnan(command[MASKED][2])


def test_default_clip_is_the_coordinate_range() -> None:
    index = MASK.index("right.x")
    assert LAYOUT.clip_low[index] == LOW[SPEC.action_index("right.x")]
    assert LAYOUT.clip_high[index] == HIGH[SPEC.action_index("right.x")]


def test_zero_residual_is_the_base_action_bit_for_bit() -> None:
    base = np.array([0.1, -0.2, 0.3, 0.4, 0.7, 0.12345678, -0.5, 0.2, 1.0, 0.33], dtype=np.float32)
    assert compose_command(base, np.zeros(3), LAYOUT).tobytes() == base.tobytes()


def test_nan_residual_stays_visible_to_the_guard() -> None:
    base = np.zeros(10, dtype=np.float32)
    command = compose_command(base, np.array([np.nan, 0.0, 0.0]), LAYOUT)
    assert np.isnan(command[SPEC.action_index("right.x")])


def test_smoothing_is_exponential_from_zero() -> None:
    smoother = ResidualSmoother(0.5, 1)
    rows = [smoother(np.array([1.0]))[0] for _ in range(3)]
    assert rows == [0.5, 0.75, 0.875]
    smoother.reset()
    assert smoother(np.array([1.0]))[0] == 0.5
    assert action_layout(contract(0.5), SPEC).smoothing == 0.5


def test_a_non_finite_base_value_on_a_masked_coordinate_is_held_not_clipped_to_a_bound() -> None:
    base = np.full(10, 0.1, dtype=np.float32)
    for bad in (np.inf, -np.inf, np.nan):
        base[SPEC.action_index("right.gripper")] = bad
        command = compose_command(base, np.zeros(3, dtype=np.float32), LAYOUT)
        assert np.isnan(command[SPEC.action_index("right.gripper")])  # the loop then holds
        assert not is_finite(command)
        others = [i for i in range(10) if i != SPEC.action_index("right.gripper")]
        assert np.isfinite(command[others]).all()
