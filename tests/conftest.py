"""Fixtures shared by the test modules."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from eval_fakes import trained_run

# pytest-xdist's workers inherit COLUMNS=80 and LINES=24, which would fix the width of the CLI's
# rich console when it is made at import; without them it follows each test's own COLUMNS, as
# in a plain pytest run.
for _name in ("COLUMNS", "LINES"):
    os.environ.pop(_name, None)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real training run on the fake task, made once per module (copy it before changing it)."""
    torch.set_num_threads(1)
    return trained_run(tmp_path_factory.mktemp("runs"), budget_s=25.0)
