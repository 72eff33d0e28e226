"""``study protocol check FILE``: validate a protocol file."""

from __future__ import annotations

import argparse

from study.protocol import default_protocol_path, load_protocol


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    p = sub.add_parser("protocol", help="validate and show study protocol files")
    psub = p.add_subparsers(dest="protocol_command", metavar="ACTION", required=True)
    check = psub.add_parser("check", help="validate a protocol file and summarise it")
    check.add_argument(
        "file", nargs="?", default=str(default_protocol_path()), help="protocol .toml (default: the paper's study)"
    )
    check.set_defaults(func=_check)


def _check(args: argparse.Namespace) -> int:
    proto = load_protocol(args.file)
    print(f"{proto.path}: valid protocol {proto.name!r} (format {proto.format_version})")
    for m in proto.modalities:
        print(f"  {m.id} {m.name}: {m.repetitions} repetitions, devices {', '.join(m.devices)}")
    print(f"  contour: {len(proto.contour.points_mm)} points, {proto.contour.length_mm():.1f} mm long")
    print(f"  RCM: {proto.rcm.point_mm.tolist()} mm; tool shaft {proto.tool.shaft_length_mm} mm")
    print(
        f"  tracker: {proto.tracker.type} at {proto.tracker.rate_hz} Hz; "
        f"TLX: {proto.tlx}; order: {proto.counterbalancing}"
    )
    missing = proto.missing_files()
    for msg in missing:
        print(f"  warning: {msg}")
    return 0
