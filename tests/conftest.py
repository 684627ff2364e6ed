"""Test-session plumbing: no HIL emulator outlives the test that started it."""

import pytest

from support import Emu


@pytest.fixture(autouse=True)
def _reap_emulators():
    yield
    Emu.reap()
