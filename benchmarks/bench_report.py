"""How the study report's run time grows with the number of participants (target: linearly).

Generates simulated data roots of 10, 100 and 999 participants (sub-001 to sub-999, the most
pseudonyms allow; 2 modalities x 3 short demos at 20 Hz, a tlx.json per modality), then times the
phases of ``study report``: reading the tree and computing the metrics, the statistics (bootstrap
CIs, mixed models, power), and the whole report with figures.  The peer column reads the same demos
with ``pandas.read_csv`` and computes L_tra and T_tot with plain numpy, a baseline for the reading
phase.

The demos last as long as a participant takes, as in any real study: each participant has a pace
(lognormal, the same in both modalities) and each demo lasts about 3 s times that pace, a little
less with each repetition, with 10 % noise (30 to 120 samples), so T_tot varies between
participants and demos and V_avg is not L_tra over a constant.  Until issue #21's report round every
demo had exactly 60 samples: T_tot was 3.0 s everywhere, no study's data, and its mixed model
fitted a flat likelihood (statsmodels' optimiser wandered over it for about 20 s of the
999-participant report and warned of an invalid square root in the standard errors).  The
baseline and this tree are timed on the same root, so the race stays fair.

Then the same ``study report`` (full report with figures) on the largest root is timed in a fresh
process for the baseline commit of issue #21 (:mod:`baseline`) and for this tree, interleaved
(baseline, ours, baseline, ours), with wall and CPU seconds, their ratio against the target of 0.5,
and whether the two wrote the same report (every CSV and PNG byte for byte, the HTML and SVG apart
from the time they were written and matplotlib's random SVG ids).

Run: ``python benchmarks/bench_report.py`` (``--quick`` for 10, 30 and 100 participants;
``--baseline REV`` or ``--baseline-path DIR`` for another baseline; ``--root DIR`` to race the
two on an existing data root too, such as the one ``study demo`` writes).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import baseline  # noqa: E402  (the benchmarks folder, whether run as a script or from run.py)

from study.questionnaires.tlx import PAIRS, weights_from_comparisons  # noqa: E402

N_DEMOS = 3
RATE_HZ = 20.0
#: a demo's typical duration (s) and the bounds of its length (samples): short, for a quick benchmark
DURATION_S = 3.0
MIN_SAMPLES, MAX_SAMPLES = 30, 120
SUBSCALES = ("MD", "PD", "TD", "PE", "EF", "FR")


def _demo_samples(rng: np.random.Generator, pace: float) -> int:
    """A demo's number of samples: :data:`DURATION_S` times ``pace`` with 10 % noise, within the bounds."""
    duration = DURATION_S * pace * rng.lognormal(0, 0.1)
    return int(np.clip(round(duration * RATE_HZ), MIN_SAMPLES, MAX_SAMPLES))


def write_tree(root: Path, n_participants: int, seed: int = 0) -> int:
    """Write a small simulated data root quickly (plain writes, the documented layout); returns demos."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True)
    header = "participant_id\tage\tsex\thandedness\tconsent\tmodality_order\tsynthetic\tenrolled_utc\n"
    rows = [
        f"sub-{i:03d}\t{rng.integers(20, 40)}\tm\tright\tyes\t{'M1,M2' if i % 2 else 'M2,M1'}\tyes\t"
        "2026-01-01T00:00:00+00:00\n"
        for i in range(1, n_participants + 1)
    ]
    (root / "participants.tsv").write_text(header + "".join(rows), encoding="utf-8")
    n = 0
    for i in range(1, n_participants + 1):
        skill = rng.lognormal(0, 0.2)
        pace = rng.lognormal(0, 0.15)  # how long this participant takes, whatever the modality
        for mod, speed in (("M1", 6.5), ("M2", 10.5)):
            folder = root / f"sub-{i:03d}" / mod
            folder.mkdir(parents=True)
            for k in range(1, N_DEMOS + 1):
                n_samples = _demo_samples(rng, pace * (1 - 0.05 * k))  # a little faster each repetition
                t = np.arange(n_samples) / RATE_HZ
                v = speed * skill * (1 + 0.03 * k)
                p = np.column_stack([v * t, 5 * np.sin(t), np.zeros_like(t)]) + rng.normal(0, 0.2, (n_samples, 3))
                valid = (rng.random(n_samples) > 0.02).astype(float)
                p[valid == 0] = np.nan
                body = "\n".join(
                    "\t".join("nan" if not np.isfinite(c) else f"{c:.6f}" for c in row)
                    for row in np.column_stack([t, p, valid])
                )
                (folder / f"demo-{k}.tsv").write_text("t_s\tx_mm\ty_mm\tz_mm\tvalid\n" + body + "\n", encoding="utf-8")
                meta = {
                    "format_version": 1,
                    "modality": mod,
                    "rate_hz": RATE_HZ,
                    "frame": "base",
                    "synthetic": True,
                    "clean_stop": True,
                    "source_device": "benchmark generator",
                    "columns": ["t_s", "x_mm", "y_mm", "z_mm", "valid"],
                    "n_rows": n_samples,
                }
                (folder / f"demo-{k}.json").write_text(json.dumps(meta), encoding="utf-8")
                n += 1
            ratings = {s: int(5 * rng.integers(0, 21)) for s in SUBSCALES}
            # 15 pairwise choices (each weight 0-5, summing to 15), as the questionnaire gives them
            weights = weights_from_comparisons(
                {"left": a, "right": b, "chosen": (a, b)[int(rng.integers(0, 2))]} for a, b in PAIRS
            )
            tlx = {
                "format_version": 1,
                "modality": mod,
                "variant": "weighted",
                "ratings": ratings,
                "weights": weights,
                "raw": sum(ratings.values()) / 6,
                "weighted": sum(weights[s] * ratings[s] for s in SUBSCALES) / 15,
                "synthetic": True,
            }
            (folder / "tlx.json").write_text(json.dumps(tlx), encoding="utf-8")
    return n


def pandas_baseline(root: Path) -> float:
    """Read every demo with pandas and compute L_tra and T_tot: the peer for the reading phase."""
    import pandas as pd

    t0 = time.perf_counter()
    for path in root.glob("sub-*/*/demo-*.tsv"):
        df = pd.read_csv(path, sep="\t")
        ok = (df["valid"] > 0.5).to_numpy()
        both = ok[1:] & ok[:-1]
        xyz = df[["x_mm", "y_mm", "z_mm"]].to_numpy()
        np.sum(np.linalg.norm(np.diff(xyz, axis=0), axis=1)[both])
        np.sum(np.diff(df["t_s"].to_numpy())[both])
    return time.perf_counter() - t0


def _children_cpu() -> float:
    """CPU seconds (user + system) of every child process waited for so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


#: Linux's prctl option that makes this process the parent of its orphaned descendants
PR_SET_CHILD_SUBREAPER = 36


def _adopt_orphans() -> bool:
    """Become the parent of orphaned descendants (Linux), so that :func:`_children_cpu` counts them.

    A report's worker processes are children of its fork server, which the report's process
    leaves running when it exits: without this, their CPU time would be nobody's.
    """
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _children() -> set[int]:
    """This process's child processes (Linux ``/proc``; empty elsewhere)."""
    pids: set[int] = set()
    for task in Path("/proc/self/task").glob("*/children"):
        pids.update(int(p) for p in task.read_text().split())
    return pids


def _reap_adopted(before: set[int]) -> None:
    """Wait for the children that were not there ``before`` (the orphans of a finished command)."""
    for pid in _children() - before:
        try:
            os.waitpid(pid, 0)
        except ChildProcessError:
            pass


#: What differs between two reports of the same data: when they were written, and the ids
#: matplotlib draws at random for each SVG (clip paths, markers, glyphs).
_WRITTEN_AT = re.compile(r"generated \d{4}-\d\d-\d\d \d\d:\d\d UTC|<dc:date>[^<]*</dc:date>")
_SVG_ID = re.compile(r"(?<![0-9A-Za-z_])(m|p|C\d+_\d+_)([0-9a-f]{10})(?![0-9A-Za-z])")


def _normalised(path: Path) -> bytes:
    """A report file's bytes without what differs between two runs on the same data."""
    data = path.read_bytes()
    if path.suffix not in (".html", ".svg"):
        return data
    text = _WRITTEN_AT.sub("", data.decode("utf-8"))
    ids: dict[str, str] = {}
    text = _SVG_ID.sub(lambda m: m.group(1) + ids.setdefault(m.group(0), f"{len(ids):010d}"), text)
    return text.encode("utf-8")


def report_differences(a: Path, b: Path) -> list[str]:
    """The files in which the reports in ``a`` and ``b`` differ (or that only one of them has)."""
    names = sorted({p.name for p in a.iterdir()} | {p.name for p in b.iterdir()})
    return [
        n for n in names if not ((a / n).is_file() and (b / n).is_file() and _normalised(a / n) == _normalised(b / n))
    ]


def race(root: Path, tree: Path, work: Path, label: str, repeats: int = 2) -> None:
    """Time ``study report ROOT`` for the baseline ``tree`` and this one, interleaved; print the ratio.

    Each run is a fresh ``python -m study report`` (imports included, as a user runs it), in ``work``
    so that no source tree is on the path but the one :func:`baseline.run_in` puts first.
    """
    sides = {"baseline": tree, "ours": baseline.REPO}
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in sides}
    for k in range(repeats):
        for name, src in sides.items():
            out = work / f"{name}-{k}"
            cpu, before = _children_cpu(), _children()
            wall = baseline.run_in(src, ["-m", "study", "report", str(root), "--out", str(out)], cwd=work)
            _reap_adopted(before)
            times[name].append((wall, _children_cpu() - cpu))
    (wall_b, cpu_b), (wall_o, cpu_o) = (tuple(map(min, zip(*times[n]))) for n in sides)
    differ = report_differences(work / "baseline-0", work / "ours-0")
    print(
        f"{label}: baseline {wall_b:.1f} s wall / {cpu_b:.1f} s CPU, ours {wall_o:.1f} s wall / {cpu_o:.1f} s CPU; "
        f"ratio {wall_o / wall_b:.2f} wall, {cpu_o / cpu_b:.2f} CPU (target <= 0.5); best of {repeats} each"
    )
    every = ", ".join(f"{n} " + " ".join(f"{w:.1f}/{c:.1f}" for w, c in times[n]) for n in sides)
    print(f"  every run (wall/CPU s): {every}")
    print("  same report: " + ("yes" if not differ else "NO, these differ: " + ", ".join(differ)))


def main(
    quick: bool = False,
    baseline_rev: str = baseline.BASELINE_REV,
    baseline_path: str | None = None,
    roots: tuple[Path, ...] = (),
) -> None:
    """Print the timing table (seconds) for growing numbers of simulated participants, then the race."""
    from analysis.dataset import load_study
    from analysis.report import build_report
    from analysis.results import compute_results

    sizes = (10, 30, 100) if quick else (10, 100, 999)
    print(
        f"study report: {N_DEMOS} demos x 2 modalities of {MIN_SAMPLES} to {MAX_SAMPLES} samples per "
        "participant, bootstrap 2000; seconds (best of 3 up to 100 participants)"
    )
    print(
        f"{'participants':>12} {'demos':>6} {'read+metrics':>13} {'pandas peer':>12} "
        f"{'statistics':>11} {'full report':>12} {'ms/participant':>15}"
    )
    per = []
    with tempfile.TemporaryDirectory(prefix="bench-report-") as tmp:
        warm = Path(tmp) / "warm-up" / "participants"  # imports, font cache: not part of any row
        write_tree(warm, 5)
        build_report(warm, warm.parent / "report", n_boot=200)
        for n in sizes:
            root = Path(tmp) / f"n{n}" / "participants"
            n_demos = write_tree(root, n)
            repeats = 3 if n <= 100 else 1  # best of 3 for the small, noisy sizes
            t_load = t_peer = t_stats = t_full = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                data = load_study(root)
                t_load = min(t_load, time.perf_counter() - t0)
                t_peer = min(t_peer, pandas_baseline(root))
                t0 = time.perf_counter()
                compute_results(data)
                t_stats = min(t_stats, time.perf_counter() - t0)
                t0 = time.perf_counter()
                build_report(root, root.parent / "report", figures=True)
                t_full = min(t_full, time.perf_counter() - t0)
            per.append(t_full / n)
            print(
                f"{n:>12d} {n_demos:>6d} {t_load:>13.2f} {t_peer:>12.2f} "
                f"{t_stats:>11.2f} {t_full:>12.2f} {1000 * t_full / n:>15.1f}"
            )
        totals = [p * s for p, s in zip(per, sizes)]
        for (n0, t0_), (n1, t1_) in zip(zip(sizes, totals), zip(sizes[1:], totals[1:])):
            print(f"marginal cost {n0} -> {n1} participants: {1000 * (t1_ - t0_) / (n1 - n0):.1f} ms per participant")
        print(
            "linear growth shows as a steady marginal cost; the fixed "
            "cost (figures, HTML, model set-up) dominates small studies"
        )
        try:
            tree = baseline.baseline_tree(baseline_rev, baseline_path)
        except RuntimeError as exc:
            print(f"no race against the baseline: {exc}")
            return
        if not _adopt_orphans():
            print("(this system cannot adopt orphaned processes: the CPU of ours leaves out its workers)")
        print(
            f"\nstudy report, baseline {baseline_path or baseline_rev} ({baseline.imported_from(tree, 'analysis')}) "
            f"against this tree ({baseline.imported_from(baseline.REPO, 'analysis')}):"
        )
        for k, (label, root) in enumerate(
            [(f"{sizes[-1]} participants", Path(tmp) / f"n{sizes[-1]}" / "participants")]
            + [(str(r), Path(r).resolve()) for r in roots]
        ):
            work = Path(tmp) / f"race-{k}"
            work.mkdir()
            race(root, tree, work, label)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10, 30 and 100 participants")
    parser.add_argument("--baseline", default=baseline.BASELINE_REV, metavar="REV", help="the baseline commit")
    parser.add_argument("--baseline-path", metavar="DIR", help="a folder holding the baseline's source instead")
    parser.add_argument("--root", action="append", default=[], metavar="DIR", help="also race on this data root")
    args = parser.parse_args()
    main(args.quick, args.baseline, args.baseline_path, tuple(Path(r) for r in args.root))
