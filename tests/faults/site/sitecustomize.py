"""Loaded by every Python process started with this folder on PYTHONPATH (the fault harness
sets it): plants the faults named in DANCE2VIDEO_FAULT in command-line children too."""

import os

if os.environ.get("DANCE2VIDEO_FAULT"):
    from tests.faults.catalogue import install_named

    install_named(os.environ["DANCE2VIDEO_FAULT"])
