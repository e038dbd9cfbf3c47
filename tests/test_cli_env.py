"""The `parts` process environment: one OpenMP thread unless the user asks for more."""

from __future__ import annotations

import os
import subprocess
import sys

PROBE = "import parts_cli.cli.app, torch; print(torch.get_num_threads())"


def _threads(**env: str) -> int:
    environ = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"} | env
    result = subprocess.run(
        [sys.executable, "-c", PROBE], env=environ, capture_output=True, text=True, check=True
    )
    return int(result.stdout.strip())


def test_cli_processes_default_to_one_torch_thread() -> None:
    # Spinning OpenMP threads of two rollout processes on a small machine starve each other.
    assert _threads() == 1


def test_a_users_thread_count_is_kept() -> None:
    assert _threads(OMP_NUM_THREADS="2") == 2
