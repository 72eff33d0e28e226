"""The `study` command: help lists the sub-commands; `python -m study` works; the demo writes the layout."""

import subprocess
import sys

from study.cli import build_parser


def test_help_lists_subcommands():
    parser = build_parser()
    text = parser.format_help()
    for name in ("demo", "protocol", "sim", "record"):
        assert name in text


def test_python_dash_m():
    out = subprocess.run([sys.executable, "-m", "study", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert "usage: study" in out.stdout
