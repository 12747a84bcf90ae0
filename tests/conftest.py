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
    """Scheduling for ``-n auto --dist loadgroup``: each module is one group (a worker runs a module
    whole, so its module fixtures are built once), except the documented commands, whose shards are
    groups of their own (one workspace each, tests/test_docs_commands.py). Those come first: they
    are the longest groups, so the other modules fill the workers around them."""
    for item in items:
        if not any(item.iter_markers("xdist_group")):
            item.add_marker(pytest.mark.xdist_group(item.path.name))
    items.sort(key=lambda item: item.path.name != "test_docs_commands.py")
