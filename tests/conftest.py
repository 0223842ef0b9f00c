"""Fixtures for every test: fail any test that leaves a python-can bus open; the torch marker.

python-can's own ``test/conftest.py`` habit: buses must be shut down, best with
``with can.Bus(...)``. The check (``runtime_helpers.no_leaked_buses``) sees buses of any
interface, the ``virtual`` one here and SocketCAN in tests/hil, and shuts a leaked one down.

``torch``: the tests of the training and export side (tests/models/, tests/export/) need torch
and carry the marker from here; a runtime test that needs torch (a model exported from torch)
carries it itself and imports torch inside the test. ``make test-edge`` runs the runtime tests
with ``-m "not torch"`` on an install without torch.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.runtime_helpers import no_leaked_buses

TORCH_ROOMS = tuple(Path(__file__).parent / room for room in ("models", "export"))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if any(Path(item.path).is_relative_to(room) for room in TORCH_ROOMS):
            item.add_marker(pytest.mark.torch)


@pytest.fixture(autouse=True)
def _no_leaked_buses() -> Iterator[None]:
    with no_leaked_buses():
        yield
