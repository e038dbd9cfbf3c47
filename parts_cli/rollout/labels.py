"""How an attempt's verdict becomes its label, and where the label came from.

Sources: `verifier` (its verdict stands), `human` (an uncertain verdict, labelled by a
person), `reviewed` (labels mode `review`: the person confirmed the verifier's verdict),
`override` (labels mode `review`: the person disagreed with the verifier),
`budget` (the motion budget ran out: failure), `guard` (a non-finite command: failure),
`deadline` (evaluation only: the task's deadline cut the attempt short: failure), `link`
(the robot's driver raised, or the link to the robot's or the policy's server failed, during
the attempt: failure).
"""

from __future__ import annotations

from dataclasses import dataclass

from parts_cli.backends.protocol import Human
from parts_cli.contract.models import Contract, LabelsMode
from parts_cli.programs.interfaces import Judgement, Verdict


@dataclass(frozen=True)
class Label:
    success: bool
    source: str
    verdict: (
        str  # the verifier's own verdict ("success", "failure", "uncertain", "budget", "guard")
    )
    reason: str = ""


def resolve_label(judgement: Judgement, contract: Contract, human: Human) -> Label:
    """Turn a final judgement into a label, asking the human where the contract says so."""
    verdict = judgement.verdict
    if verdict == Verdict.UNCERTAIN:
        success = bool(human.label(contract.subtask, dict(judgement.evidence)))
        return Label(success, "human", verdict.value, judgement.reason)
    success = verdict == Verdict.SUCCESS
    if contract.labels == LabelsMode.review:
        reviewed = bool(human.label(contract.subtask, dict(judgement.evidence)))
        source = "reviewed" if reviewed == success else "override"
        return Label(reviewed, source, verdict.value, judgement.reason)
    return Label(success, "verifier", verdict.value, judgement.reason)


def budget_label(contract: Contract, human: Human, evidence: dict[str, object]) -> Label:
    """The motion budget ran out: a failure (reviewed by the human in `review` mode)."""
    if contract.labels == LabelsMode.review and human.label(contract.subtask, dict(evidence)):
        return Label(True, "override", "budget", "motion budget")
    return Label(False, "budget", "budget", "motion budget")


GUARD_LABEL = Label(False, "guard", "guard", "non-finite command held; attempt failed")
DEADLINE_LABEL = Label(
    False, "deadline", "deadline", "the task's deadline ended the attempt (evaluation)"
)


def link_label(error: Exception) -> Label:
    """The attempt in progress when the robot or a link failed: a failure, never a success."""
    return Label(False, "link", "link", f"the robot failed during the attempt: {error}")
