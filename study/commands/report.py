"""``study report DATA_DIR --out OUT_DIR [--pdf]``: metrics, statistics, figures and the HTML report."""

from __future__ import annotations

import argparse
from pathlib import Path

from study.commands import args as types


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    """Add the ``report`` command."""
    p = sub.add_parser(
        "report",
        help="analyse a study's data root: metrics.csv, stats.csv, reproduction.csv, figures, report.html",
        description=(
            "Turn a participants/ tree (real or simulated) into per-demonstration metrics, the paper's and the "
            "paired tests, a mixed model, power analysis, figures and a self-contained report.html. "
            "Whatever cannot be used is skipped and listed with the reason."
        ),
    )
    p.add_argument(
        "data_dir",
        type=Path,
        metavar="DATA_DIR",
        help="the data root (participants.tsv, sub-*), or the folder `study demo --out` wrote",
    )
    p.add_argument(
        "--out", type=Path, required=True, metavar="OUT_DIR", help="folder for the report files (created if needed)"
    )
    p.add_argument("--pdf", action="store_true", help="also write report.pdf (figures and the main tables)")
    p.add_argument(
        "--bootstrap",
        type=types.ranged_int(100, None, "at least 100 resamples (a 95 % CI needs them)"),
        default=2000,
        metavar="N",
        help="bootstrap resamples for the effect-size CIs (default 2000)",
    )
    p.add_argument("--seed", type=types.non_negative_int, default=0, help="seed of the bootstrap (default 0)")
    p.add_argument("--no-figures", action="store_true", help="tables and HTML only (faster)")
    p.add_argument(
        "--jobs",
        type=types.positive_int,
        default=None,
        metavar="N",
        help="worker processes for the mixed models and figures (default: one per CPU core, at most 4; "
        "1: none); the report is the same for any N",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from analysis.workers import Workers
    from study.errors import StudyError

    if args.bootstrap < 100:
        raise StudyError(f"--bootstrap {args.bootstrap}: use at least 100 resamples for a 95 % CI (default 2000)")
    with Workers(args.jobs) as workers:  # started before the report's imports, which their start overlaps
        from analysis.report import build_report

        summary = build_report(
            args.data_dir,
            args.out,
            pdf=args.pdf,
            n_boot=args.bootstrap,
            seed=args.seed,
            figures=not args.no_figures,
            workers=workers,
        )
    res = summary.results
    print(
        f"report of {summary.n_participants} participants and "
        f"{summary.n_demos} demonstrations written to {summary.out_dir}"
    )
    if summary.synthetic:
        print("  SYNTHETIC DATA: simulated participants and devices")
    if res is not None and len(res.stats):
        print("  primary test (signed-rank on per-participant values):")
        for r in res.stats[res.stats["test"] == "signed_rank"].itertuples():
            if r.n:
                print(
                    f"    {r.metric:13s} n={r.n:<4d} p={r.p_value:.3g}  p_holm={r.p_holm:.3g}  "
                    f"r={r.effect_size:+.2f} [{r.ci_low:+.2f}, {r.ci_high:+.2f}]"
                )
    for line in summary.figures_missing:
        print(f"  {line}")
    if summary.skipped:
        print(f"  skipped {len(summary.skipped)} item(s) (listed in skipped.csv and report.html):")
        for what, why in summary.skipped[:10]:
            print(f"    {what}: {why}")
        if len(summary.skipped) > 10:
            print(f"    ... and {len(summary.skipped) - 10} more")
    print(f"  open {summary.out_dir / 'report.html'}")
    return 0
