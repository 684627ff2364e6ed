"""Test-session plumbing: no HIL emulator outlives the test that started it, and the end-to-end
modules carry the ``slow`` mark, so that ``pytest -m "not slow and not long_hil"`` is the fast path
of unit and property tests (README)."""

from pathlib import Path

import pytest

from support import Emu

#: modules of end-to-end runs through real processes, most in real time (seconds to minutes each)
END_TO_END = {"test_hil.py", "test_daemon.py", "test_logging.py", "test_identify.py", "test_bringup.py",
              "test_telemetry.py", "test_report.py", "test_firmware_c.py", "test_service.py",
              "test_sidecar.py", "test_study.py", "test_tune.py", "test_seams.py", "test_mcu_seam.py",
              "test_readme.py", "test_container.py", "test_foxglove.py", "test_sitl.py", "test_startup.py"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if Path(str(item.fspath)).name in END_TO_END:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(autouse=True)
def _reap_emulators():
    yield
    Emu.reap()
