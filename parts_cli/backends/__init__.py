"""Backends: the robot (sim or real) behind one small protocol."""
