"""`study` sub-commands for this topic (not built yet: see the open issues)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    """Add this topic's sub-commands to ``sub`` (or to a shared group such as ``groups["sim"]``)."""
