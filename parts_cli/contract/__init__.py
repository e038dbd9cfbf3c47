"""The contract: a human's YAML for one bottleneck subtask."""

from parts_cli.contract.models import Contract

__all__ = ["Contract"]
