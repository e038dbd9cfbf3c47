"""Measure a residual written by hand on the held-out seeds of `parts eval --local`.

The rule here is a timed correction: zero while the base policy's nominal command on one
masked coordinate stays above a threshold, a fixed value (in the coordinate's own units)
from the row where it falls below. For the LEGO grasp that is "close harder once the base
starts closing", the correction a learned residual has to find from the paper's open entry,
where a constant one (`parts eval --local --constant`) closes the fingers too early:

    python examples/hand_written_residual.py --contract examples/contracts/lego_grasp_open_entry.yaml \
        --coordinate right.gripper --below 0.75 --value -0.5 --attempts 80

Any module with the actor's call signature, state (B, S) and nominal chunk (B, C, A) in,
normalised residual (B, C, d_k) in [-1, 1] out, can stand in for the learned actor the same way.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import cast

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from torch import nn  # noqa: E402

from parts_cli.errors import InputError  # noqa: E402
from parts_cli.evaluation.stats import wilson_interval  # noqa: E402
from parts_cli.policy.residual import ResidualActor  # noqa: E402
from parts_cli.rollout.composition import action_layout  # noqa: E402
from parts_cli.rollout.local_eval import HELD_OUT_SEED_BASE, evaluate_local  # noqa: E402
from parts_cli.rollout.session import open_session  # noqa: E402


class TimedCorrection(nn.Module):
    """u = value / bound on `row` of the residual from every chunk row whose nominal command on
    `action_index` is below `below`; zero elsewhere and on the other masked coordinates."""

    def __init__(self, action_index: int, row: int, residual_dim: int, below: float, u: float):
        super().__init__()
        self.action_index, self.row, self.residual_dim = action_index, row, residual_dim
        self.below, self.u = below, u

    def forward(self, state: torch.Tensor, nominal: torch.Tensor) -> torch.Tensor:
        """state (B, S), nominal (B, C, A) -> U (B, C, d_k)."""
        closing = nominal[..., self.action_index] < self.below  # (B, C)
        residual = torch.zeros(*closing.shape, self.residual_dim, dtype=nominal.dtype)
        residual[..., self.row] = closing.to(nominal.dtype) * self.u
        return residual


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--contract", type=Path, required=True)
    parser.add_argument("--coordinate", required=True, help="a coordinate of the contract's mask")
    parser.add_argument("--below", type=float, required=True, help="nominal threshold")
    parser.add_argument("--value", type=float, required=True, help="correction, coordinate units")
    parser.add_argument("--attempts", type=int, default=80)
    args = parser.parse_args(argv)
    if args.attempts < 1:
        parser.error("--attempts: at least 1")
    try:
        session = open_session([args.contract])
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    contract = session.contracts[0]
    if args.coordinate not in contract.action.mask:
        parser.error(f"--coordinate: {args.coordinate!r} is not in {contract.name}'s mask")
    layout = action_layout(contract, session.spec)
    row = contract.action.mask.index(args.coordinate)
    bound = float(layout.bounds[row])
    if abs(args.value) > bound:
        parser.error(f"--value: {args.value:g} exceeds the bound {bound:g} of {args.coordinate}")
    actor = TimedCorrection(
        action_index=int(layout.mask_index[row]),
        row=row,
        residual_dim=layout.residual_dim,
        below=args.below,
        u=args.value / bound,
    )
    # the runtime only calls the actor: any module with its signature stands in for one
    actors = {contract.name: cast(ResidualActor, actor)}
    result = evaluate_local(session, actors, args.attempts)[contract.name]
    low, high = wilson_interval(result.successes, result.attempts)
    print(
        f"{contract.name}: {args.coordinate} {args.value:+g} once the base's command is below "
        f"{args.below:g}: {result.successes}/{result.attempts} = {result.success_rate:.1%} "
        f"[{low:.2f}, {high:.2f}] (ground truth {result.true_success_rate:.1%}; "
        f"seeds from {HELD_OUT_SEED_BASE})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
