"""Learners: chunk-level TD3+BC per bottleneck, and the online training driver."""
