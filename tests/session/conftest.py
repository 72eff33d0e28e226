"""Shared fixtures: a short protocol (two repetitions per modality) and a data root."""

import time

import pytest

from study.data import DemoWriter
from study.protocol import default_protocol_path, load_protocol


def write_protocol(folder, *, repetitions=2, counterbalancing="latin_square", tlx="weighted"):
    text = default_protocol_path().read_text(encoding="utf-8")
    text = text.replace('"roms/', f'"{default_protocol_path().parent.as_posix()}/roms/')  # the copy lives elsewhere
    text = text.replace("repetitions = 6", f"repetitions = {repetitions}")
    text = text.replace('counterbalancing = "latin_square"', f'counterbalancing = "{counterbalancing}"')
    text = text.replace('tlx = "weighted"', f'tlx = "{tlx}"')
    path = folder / "study.toml"
    path.write_text(text, encoding="utf-8")
    return load_protocol(path)


@pytest.fixture
def make_protocol():
    return write_protocol


@pytest.fixture
def recorder():
    return hold_recorder


@pytest.fixture
def protocol(tmp_path):
    return write_protocol(tmp_path)


@pytest.fixture
def root(tmp_path):
    return tmp_path / "participants"


def hold_recorder(request):
    """A recorder that writes samples at about 200 Hz until the stop event, like a device recorder."""
    meta = {
        **request.sidecar,
        "source_device": "test recorder",
        "rate_hz": 200.0,
        "frame": "base",
        "calibration": "none",
        "synthetic": True,
    }
    t0 = time.monotonic()
    with DemoWriter(request.path, ("t_s", "x_mm", "y_mm", "z_mm"), meta) as w:
        i = 0
        while not request.stop_event.wait(0.005):
            w.write_row((time.monotonic() - t0, float(i), 0.0, 0.0))
            i += 1
            if i > 20000:
                raise RuntimeError("never stopped")
    return {"rows": i}
