"""Failures of a network link; the runtime marks an attempt in progress as failed on these."""

from __future__ import annotations

from parts_cli.errors import RobotFault


class LinkError(RobotFault):
    """A server is unreachable, stopped answering, closed the link or sent a bad frame."""


class PolicyServerError(LinkError):
    """The base policy's server failed (openpi protocol)."""


class RobotLinkError(LinkError):
    """The robot server failed or the link to it was lost."""
