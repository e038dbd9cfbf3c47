"""parts: Policy Adaptation with RL on Targeted Subtasks."""

__version__ = "0.1.0"
