"""Failures of a network link; the runtime marks an attempt in progress as failed on these.
And the one failure at a robot server that is not the link's: `RobotHumanError`."""

from __future__ import annotations

from parts_cli.errors import PartsRuntimeError, RobotFault


class LinkError(RobotFault):
    """A server is unreachable, stopped answering, closed the link or sent a bad frame."""


class PolicyServerError(LinkError):
    """The base policy's server failed (openpi protocol)."""


class RobotLinkError(LinkError):
    """The robot server failed or the link to it was lost."""


class RobotHumanError(PartsRuntimeError):
    """The robot server could not ask its human for an answer (a label, a scene restore):
    with `--human terminal`, nobody is at its terminal (standard input closed). The link is
    fine, so this is no `RobotFault`: the attempt waiting on the answer is not recorded (its
    label is unknown, not a failure), what was recorded before stays, the command ends (exit 1)."""
