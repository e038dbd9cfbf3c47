"""Policies: the frozen base policy and the residual actor-critic."""
