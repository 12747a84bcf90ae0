"""Fixtures shared by the test modules."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))  # tests/doc_commands.py, tests/clitools.py


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One intra-op thread in the test process: the models here are tiny, and on a 2-core machine a
    second OpenMP thread only waits for whatever else runs on the other core."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def shipped_checkpoint() -> Path:
    """The trained KDP-small checkpoint shipped in checkpoints/ (read-only: copy it to change it)."""
    return REPO / "checkpoints" / "kdp_small"




def pytest_collection_modifyitems(config, items):
    """The documented commands first: they are the longest module, and they run in one process (in
    order, in one workspace), so with ``-n auto --dist loadfile`` the other modules fill the other
    workers around them instead of leaving that module to run alone at the end."""
    items.sort(key=lambda item: item.path.name != "test_docs_commands.py")
