"""pytest plugin: ``python -m pytest -p tests.faults.plugin`` with DANCE2VIDEO_FAULT=NAME[,NAME]
plants those faults (``tests.faults.catalogue``) before any test module is imported."""

from __future__ import annotations

import os


def pytest_configure(config):
    names = os.environ.get("DANCE2VIDEO_FAULT", "")
    if names:
        from tests.faults.catalogue import install_named

        install_named(names)


def pytest_report_header(config):
    names = os.environ.get("DANCE2VIDEO_FAULT", "")
    return f"planted faults: {names}" if names else None
