"""The report's worker processes (:mod:`analysis.workers`): the same report with one process or several."""

from __future__ import annotations

import logging
import multiprocessing
import os
import re
import sys
import types
from pathlib import Path

import analysis.dataset
import analysis.report
from analysis.report import build_report
from analysis.workers import Workers, default_workers, main_runs_again

_WRITTEN_AT = re.compile(r"generated \d{4}-\d\d-\d\d \d\d:\d\d UTC")


def _started(workers: Workers) -> Workers:
    """``workers`` once a worker answers (so the fits go to the workers, not here while they start)."""
    assert workers.n == 2
    assert workers.submit(os.getpid).result() != os.getpid()
    return workers


def _report_files(out: Path) -> dict[str, bytes]:
    """Every file of a report; the HTML without the time it was written."""
    files = {p.name: p.read_bytes() for p in out.iterdir()}
    files["report.html"] = _WRITTEN_AT.sub("", files["report.html"].decode("utf-8")).encode("utf-8")
    return files


def test_the_report_is_the_same_with_one_process_and_with_two(make_tree, known, tmp_path, monkeypatch):
    root = known.add_shared_condition(make_tree(), n_participants=4)
    monkeypatch.setattr(analysis.dataset, "LOAD_CHUNK", 1)  # each participant read by a worker
    here = build_report(root, tmp_path / "here", n_boot=200, workers=Workers(1))
    with _started(Workers(2)) as workers:
        pooled = build_report(root, tmp_path / "pooled", n_boot=200, workers=workers)
    assert here.figures_missing == pooled.figures_missing == []
    a, b = _report_files(tmp_path / "here"), _report_files(tmp_path / "pooled")
    assert sorted(a) == sorted(b)
    assert "shared_control_run.png" in a and "mixed_model.csv" in a
    for name in a:
        if not name.endswith(".svg"):  # matplotlib draws an SVG's ids at random
            assert a[name] == b[name], name
    assert here.results is not None and pooled.results is not None
    assert here.results.mixed.equals(pooled.results.mixed)


def _broken_figure(res: object) -> None:
    raise ValueError("no axes for this")


def test_a_failing_figure_job_is_a_note_and_the_rest_is_drawn(tree, tmp_path, monkeypatch):
    figures = (*analysis.report.FIGURES, ("broken", "A broken figure", _broken_figure))
    monkeypatch.setattr(analysis.report, "FIGURES", figures)
    note = "A broken figure: not drawn (ValueError: no axes for this)"
    with _started(Workers(2)) as workers:
        pooled = build_report(tree, tmp_path / "pooled", n_boot=200, workers=workers)
    here = build_report(tree, tmp_path / "here", n_boot=200, workers=Workers(1))
    assert pooled.figures_missing == here.figures_missing == [note]
    for out in ("pooled", "here"):
        html = (tmp_path / out / "report.html").read_text(encoding="utf-8")
        assert note in html
        assert html.count("data:image/png;base64,") == len(figures) - 1
        assert not (tmp_path / out / "broken.png").exists()


def _exit_in_a_worker(value: int) -> int:
    if multiprocessing.parent_process() is not None:
        os._exit(3)  # as a worker killed from outside
    return value * 2


def test_a_worker_that_dies_costs_the_job_nothing():
    with Workers(2) as workers:
        assert workers.submit(_exit_in_a_worker, 21).result() == 42
        assert workers.submit(_exit_in_a_worker, 5).result() == 10  # the pool is broken: done here


def test_one_core_runs_everything_here(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert default_workers() == 1
    with Workers() as workers:
        assert workers.n == 1
        assert workers.submit(os.getpid).result() == os.getpid()


def test_a_main_script_without_guard_gets_no_pool(tmp_path, monkeypatch):
    def main_module(source: str) -> types.ModuleType:
        path = tmp_path / "script.py"
        path.write_text(source, encoding="utf-8")
        module = types.ModuleType("__main__")
        module.__file__ = str(path)
        return module

    monkeypatch.setitem(sys.modules, "__main__", main_module("from analysis.report import build_report\n"))
    assert main_runs_again()
    assert Workers(2).n == 1
    monkeypatch.setitem(sys.modules, "__main__", main_module('if __name__ == "__main__":\n    pass\n'))
    assert not main_runs_again()


def _log_a_warning(text: str) -> int:
    logging.getLogger("analysis.figures").warning("cannot read %s", text)
    return os.getpid()


def test_a_workers_log_records_reach_this_process(caplog):
    caplog.set_level(logging.WARNING)
    with Workers(2) as workers:
        assert workers.submit(_log_a_warning, "demo-1.tsv").result() != os.getpid()
    assert [(r.name, r.levelno, r.getMessage()) for r in caplog.records] == [
        ("analysis.figures", logging.WARNING, "cannot read demo-1.tsv")
    ]
