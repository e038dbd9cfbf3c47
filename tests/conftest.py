"""Fixtures shared by the test modules."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from eval_fakes import trained_run


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real training run on the fake task, made once per module (copy it before changing it)."""
    torch.set_num_threads(1)
    return trained_run(tmp_path_factory.mktemp("runs"), budget_s=25.0)
