"""``study export bids|mcap DATA --out DIR`` and ``study view DATA``: the field's formats and viewers."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    """Add the ``export`` group (``bids``, ``mcap``) and the ``view`` command."""
    export = sub.add_parser(
        "export",
        help="write a study in a community format: Motion-BIDS, MCAP (Foxglove)",
        description="Write a study's data root in a format other tools read without this platform's code.",
    )
    fmt = export.add_subparsers(dest="format", metavar="FORMAT", required=True)
    groups["export"] = fmt

    bids = fmt.add_parser(
        "bids",
        help="the study as a Motion-BIDS dataset (BIDS 1.9+ motion datatype), accepted by the official validator",
        description=(
            "Every usable demonstration of every enrolled, consenting participant becomes a motion recording "
            "with its _motion.json and _channels.tsv; the NASA-TLX goes to phenotype/, reproductions to "
            "derivatives/. See docs/data-format.md, section Motion-BIDS."
        ),
    )
    bids.add_argument("data_dir", type=Path, metavar="DATA", help="the data root, or the folder `study demo` wrote")
    bids.add_argument("--out", type=Path, required=True, metavar="DIR", help="the BIDS dataset folder to write")
    bids.set_defaults(func=_bids)

    mcap = fmt.add_parser(
        "mcap",
        help="each demonstration and reproduction as an MCAP file with Foxglove schemas",
        description=(
            "One .mcap file per demonstration and per reproduction run: frame transforms, the tool tip, the "
            "LWR 4+ joint states, the RCM point and the learned GMR mean and tube, which Foxglove's 3D panel "
            "shows without configuration. See docs/data-format.md, section MCAP."
        ),
    )
    mcap.add_argument("data_dir", type=Path, metavar="DATA", help="the data root, or the folder `study demo` wrote")
    mcap.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for the .mcap files")
    mcap.add_argument("--participant", default=None, metavar="ID", help="only this participant (e.g. sub-01)")
    mcap.set_defaults(func=_mcap)

    view = sub.add_parser(
        "view",
        help="open a study's recordings in the Rerun viewer, or save them as an .rrd file",
        description=(
            "The phantom contour, every demonstration per modality with its validity, the GMR mean and 2-sigma "
            "tube, each reproduction with the arm and the RCM, and time series of speed, e_tra and e_rcm, one "
            "timeline per recording. See docs/data-format.md, section Rerun viewer."
        ),
    )
    view.add_argument("data_dir", type=Path, metavar="DATA", help="the data root, or the folder `study demo` wrote")
    view.add_argument("--participant", default=None, metavar="ID", help="only this participant (e.g. sub-01)")
    view.add_argument(
        "--save", type=Path, default=None, metavar="FILE", help="write FILE.rrd instead of opening the viewer"
    )
    view.add_argument(
        "--protocol",
        type=Path,
        default=None,
        metavar="FILE",
        help="protocol whose phantom contour is shown (default: the one the session logs name, else the shipped one)",
    )
    view.set_defaults(func=_view)


def _bids(args: argparse.Namespace) -> int:
    from study.export.bids import export_bids

    summary = export_bids(args.data_dir, args.out)
    print(summary)
    return 0


def _mcap(args: argparse.Namespace) -> int:
    from study.errors import StudyError
    from study.export.foxglove import export_study_mcap

    result = export_study_mcap(args.data_dir, args.out, participant=args.participant)
    if not result.paths:
        why = "; ".join(f"{s.what}: {s.reason}" for s in result.skipped[:5]) or "no demonstrations or runs found"
        raise StudyError(f"nothing to export from {args.data_dir} ({why})")
    print(f"wrote {len(result.paths)} MCAP file(s) to {args.out}")
    if result.skipped:
        print(f"  left out {len(result.skipped)} item(s), listed with the reason:")
        for s in result.skipped:
            print(f"    {s.what}: {s.reason}")
    return 0


def _view(args: argparse.Namespace) -> int:
    from study.export.viewer import view

    saved = view(args.data_dir, participant=args.participant, save=args.save, protocol=args.protocol)
    if saved is not None:
        print(f"wrote {saved}")
    return 0
