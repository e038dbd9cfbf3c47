"""The task-level policy selector: composes the entry selectors of a task's contracts.

- `compose.requires`: an ordered chain; a contract may start only after every
  contract it requires has succeeded in this episode.
- `compose.alternatives` + `priority`: among the entries that qualify on the same
  observation, the highest priority wins (ties: the order the contracts were given).
  Once one member of a group has succeeded, the group's non-recurring members do
  not start again in the episode.
- `compose.recurs`: handled by each entry selector (activates again at each new entry).

Latching: once a bottleneck is selected, `select` returns it until `attempt_ended`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from parts_cli.backends.protocol import Observation
from parts_cli.contract.models import Contract
from parts_cli.programs.interfaces import Selector


@dataclass(frozen=True)
class _Member:
    contract: Contract
    selector: Selector
    order: int


class TaskSelector:
    """Decides g_t over several bottlenecks, each with its own entry selector."""

    def __init__(self, contracts: Sequence[Contract], selectors: dict[str, Selector]) -> None:
        self.members = [
            _Member(contract, selectors[contract.name], order)
            for order, contract in enumerate(contracts)
        ]
        # Highest priority first; the given order breaks ties.
        self.members.sort(key=lambda member: (-member.contract.compose.priority, member.order))
        self.reset()

    def reset(self) -> None:
        """A new episode begins."""
        self.active: str | None = None
        self.succeeded: set[str] = set()
        for member in self.members:
            member.selector.reset()

    def select(self, obs: Observation) -> str | None:
        """The active bottleneck's name, or None to leave the base policy in control."""
        if self.active is not None:
            return self.active
        for member in self.members:
            if not self._eligible(member.contract):
                continue
            name = member.selector.select(obs)
            if name is not None:
                self.active = name
                return name
        return None

    def _eligible(self, contract: Contract) -> bool:
        """Requirements met, and no alternative already succeeded (unless it recurs)."""
        if not all(required in self.succeeded for required in contract.compose.requires):
            return False
        group = contract.compose.alternatives
        if group is None or contract.compose.recurs:
            return True
        return not any(
            member.contract.name in self.succeeded
            for member in self.members
            if member.contract.compose.alternatives == group
        )

    def attempt_ended(self, name: str, success: bool) -> None:
        """Forward the end of an attempt; a success advances the chains."""
        for member in self.members:
            if member.contract.name == name:
                member.selector.attempt_ended(name, success)
        if success:
            self.succeeded.add(name)
        if self.active == name:
            self.active = None

    def rearm(self, name: str) -> None:
        """The scene was put back at `name`'s entry: its requirements count as met."""
        self.active = None
        self.succeeded.update(self._requirements(name))
        group = next(
            (m.contract.compose.alternatives for m in self.members if m.contract.name == name), None
        )
        self.succeeded -= {name} | {
            member.contract.name
            for member in self.members
            if group is not None and member.contract.compose.alternatives == group
        }
        for member in self.members:
            if member.contract.name == name:
                member.selector.rearm(name)

    def _requirements(self, name: str) -> set[str]:
        """Every contract `name` requires, directly or through the chain."""
        by_name = {member.contract.name: member.contract for member in self.members}
        found: set[str] = set()
        pending = list(by_name[name].compose.requires) if name in by_name else []
        while pending:
            required = pending.pop()
            if required not in found:
                found.add(required)
                pending.extend(by_name[required].compose.requires if required in by_name else [])
        return found
