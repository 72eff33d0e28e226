"""The main job against the baseline commit: ``study demo`` with its defaults, the two interleaved.

Issue #21, targets 1 and 4 (second half): ``study demo`` (devices over their protocols, the report
with figures) takes at most 0.4x the wall time of the baseline commit (:mod:`baseline`) on the same
machine in the same run, at ``--participants 2`` and 10, with the same files and the same report
numbers for the same seed; and its time per participant is constant from 2 to 20 participants.

Each size runs the baseline, then today's code, each a fresh process in a folder of its own (so
the machine's state at the time weighs on both alike); at 2 participants the pair runs twice
(baseline, today, baseline, today) and the fastest run of each side counts (:data:`REPEATS`).
The files are compared with :func:`study.sim.compare.tree_differences` (every sample, frame
number and metric; wall-clock fields left out), the report's tables (``report/*.csv``) byte for
byte.  The growth rows run today's code alone without the report (``--no-report``), each size
twice in turn (2, 10, 20, 2, 10, 20; the fastest run of each counts, :data:`GROWTH_REPEATS`), and
print the per-participant marginal cost, the extra time one more participant takes, between the
sizes.

Run: ``python benchmarks/bench_main.py`` (2 and 10 participants, growth to 20 twice: about 30 minutes
on 2 cores) or ``--quick`` (2 participants, growth 2 -> 5); ``--baseline REV`` or
``--baseline-path DIR`` choose the baseline.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from baseline import BASELINE_REV, REPO, baseline_tree, env_for, imported_from  # noqa: E402

from study.sim.compare import tree_differences  # noqa: E402

TARGET_RATIO = 0.4
#: what the session logs gained after the baseline (issue 20: the ``session_started`` record names
#: the shared-control condition, null in the paper's protocol); left out of the comparison, and said
ADDED_SINCE_BASELINE = ("shared_control",)
#: runs of each side at a size (best of them): the small study is short enough to run twice, and its
#: ratio is the one a disturbance of a few seconds moves most
REPEATS = {2: 2}
#: runs of each growth size (today's code, no report), interleaved; the fastest of each counts
GROWTH_REPEATS = 2
TARGET_GROWTH = 0.15  # marginal cost per participant the same within 15 % from 2 to 20
_WRITTEN = re.compile(r"simulated study written to .* synthetic data, ([0-9.]+) s\)")


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _run(tree: Path, out: Path, n: int, report: bool = True) -> dict[str, float]:
    """Time one ``study demo``; the study part is read from its own summary line.

    ``cpu_s`` is the CPU of the whole process tree (the command, its simulators and workers: each
    waits for its children, so their time is in the command's ``RUSAGE_CHILDREN`` share).
    """
    argv = [sys.executable, "-m", "study", "demo", "--participants", str(n), "--out", str(out)]
    if not report:
        argv.append("--no-report")
    cpu = _children_cpu_s()
    start = time.perf_counter()
    proc = subprocess.run(argv, cwd=out.parent, env=env_for(tree), capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    cpu = _children_cpu_s() - cpu
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"study demo --participants {n} with {tree} exited {proc.returncode}:\n{tail}")
    found = _WRITTEN.search(proc.stdout)
    return {"wall_s": wall, "cpu_s": cpu, "study_s": float(found.group(1)) if found else float("nan")}


def _best_of_interleaved(base: Path, work: Path, n: int, repeats: int) -> tuple[dict[str, float], dict[str, float]]:
    """Run the baseline and today's code ``repeats`` times in turn at ``n`` participants; the fastest
    run of each (the one the machine disturbed least), its folders ``base-<n>`` and ``ours-<n>`` kept."""
    best: dict[str, dict[str, float]] = {}
    for k in range(repeats):
        for name, tree in (("base", base), ("ours", REPO)):
            out = work / f"{name}-{n}-{k}"
            run = _run(tree, out, n)
            if repeats > 1:
                print(f"    {name} --participants {n}, run {k + 1} of {repeats}: {run['wall_s']:.1f} s", flush=True)
            if name not in best or run["wall_s"] < best[name]["wall_s"]:
                best[name] = run
                keep = work / f"{name}-{n}"
                shutil.rmtree(keep, ignore_errors=True)
                out.rename(keep)
            else:
                shutil.rmtree(out, ignore_errors=True)
    return best["base"], best["ours"]


def _same_report(a: Path, b: Path) -> list[str]:
    names = sorted({p.name for p in a.glob("*.csv")} | {p.name for p in b.glob("*.csv")})
    return [
        n
        for n in names
        if not (a / n).is_file() or not (b / n).is_file() or (a / n).read_bytes() != (b / n).read_bytes()
    ]


def main(quick: bool = False, rev: str = BASELINE_REV, baseline_path: str | None = None, keep: bool = False) -> None:
    base = baseline_tree(rev, baseline_path)
    print(f"baseline {rev if baseline_path is None else base}: study imported from {imported_from(base)}")
    print(f"today: study imported from {imported_from(REPO)}")
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f} before")
    sizes = (2,) if quick else (2, 10)
    growth = (2, 5) if quick else (2, 10, 20)
    work = Path(tempfile.mkdtemp(prefix="bench-main-"))
    head = (
        f"{'study demo (defaults, with the report)':<40} {'baseline s':>10} {'today s':>8} {'ratio':>6} {'target':>7}"
    )
    print(f"\n{head}  CPU s (baseline, today); files, report tables")
    for n in sizes:
        b, o = _best_of_interleaved(base, work, n, REPEATS.get(n, 1))
        diffs = tree_differences(
            work / f"base-{n}" / "participants", work / f"ours-{n}" / "participants", also_skip=ADDED_SINCE_BASELINE
        )
        tables = _same_report(work / f"base-{n}" / "report", work / f"ours-{n}" / "report")
        ratio = o["wall_s"] / b["wall_s"]
        verdict = "met" if ratio <= TARGET_RATIO else "NOT met"
        files = "same (but the session log's shared_control: null)" if not diffs else f"{len(diffs)} differ"
        tabs = "same" if not tables else "differ: " + ", ".join(tables)
        row = f"{f'--participants {n}':<40} {b['wall_s']:>10.1f} {o['wall_s']:>8.1f} {ratio:>6.2f} {'<= 0.4':>7}"
        cpu = f"CPU {b['cpu_s']:.0f}, {o['cpu_s']:.0f} s"
        print(f"{row}  {verdict}; {cpu}; files {files}, tables {tabs}")
        for line in diffs[:5]:
            print(f"    {line}")
    head = f"{'growth (today; the study, not the report)':<40} {'study s':>10} {'s/part.':>8} {'marginal s/part.':>22}"
    print(f"\n{head}")
    growth_s: dict[int, float] = {}
    for k in range(GROWTH_REPEATS):  # every size once, then again: a disturbance weighs on one run of a size
        for n in growth:
            run_s = _run(REPO, work / f"growth-{n}-{k}", n, report=False)["study_s"]
            shutil.rmtree(work / f"growth-{n}-{k}", ignore_errors=True)
            print(f"    --participants {n} --no-report, run {k + 1} of {GROWTH_REPEATS}: {run_s:.1f} s", flush=True)
            growth_s[n] = min(run_s, growth_s.get(n, math.inf))
    study_s = growth_s
    marginals = []
    for i, n in enumerate(growth):
        marginal = ""
        if i:
            prev = growth[i - 1]
            marginals.append((study_s[n] - study_s[prev]) / (n - prev))
            marginal = f"{marginals[-1]:.1f} ({prev} -> {n})"
        print(f"{f'--participants {n}':<40} {study_s[n]:>10.1f} {study_s[n] / n:>8.1f} {marginal:>22}")
    if len(marginals) > 1:
        spread = abs(marginals[-1] - marginals[0]) / marginals[0]
        verdict = "met" if spread <= TARGET_GROWTH else "NOT met"
        print(f"marginal cost, first against last step: {100 * spread:.0f} % apart (target <= 15 %): {verdict}")
    print(f"load after: {os.getloadavg()[0]:.2f}")
    if keep:
        print(f"outputs kept in {work}")
    else:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 participants; growth 2 -> 5")
    parser.add_argument("--baseline", default=BASELINE_REV, help=f"baseline commit (default {BASELINE_REV})")
    parser.add_argument("--baseline-path", default=None, help="a folder holding the baseline's source instead")
    parser.add_argument("--keep", action="store_true", help="keep the studies written (in a temporary folder)")
    args = parser.parse_args()
    main(args.quick, args.baseline, args.baseline_path, args.keep)
