"""Shared fixtures: the protocol's ROM files and simulator processes on loopback (cleaned up always)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from study.protocol import load_protocol
from study.sim.capi import start_simulator

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")


@pytest.fixture(scope="session")
def roms() -> tuple[Path, Path]:
    t = load_protocol().tracker
    return (t.probe_rom, t.reference_rom)


@pytest.fixture
def simulator():
    """``simulator(config, transport="tcp")`` starts a CAPI simulator process; all are stopped after the test."""
    started = []

    def start(config, transport="tcp"):
        handle = start_simulator(config, port=0, transport=transport)
        started.append(handle)
        return handle

    yield start
    for handle in started:
        handle.stop()
