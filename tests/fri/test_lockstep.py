"""The virtual KRC on its simulated clock: the same packets, one KRC cycle per row whatever the wall clock does.

(How much faster than real time it runs is a figure of ``benchmarks/bench_fri.py``.)
"""

import threading

import numpy as np

from study.data import read_demo
from study.devices.fri import FriRemote
from study.recording.robot import record_robot_demo
from study.sim.krc import KrcProcess
from study.sim.krc.krc import LOCKSTEP_STALL_S
from study.sim.krc.process import simulated_robot_demo
from study.sim.participant import ParticipantTraits


def test_lockstep_demo_is_one_krc_cycle_per_row(tmp_path):
    out = tmp_path / "demo-1.tsv"
    summary, report = simulated_robot_demo(
        out,
        ParticipantTraits(),
        seed=4,
        cycle_ms=5.0,
        contour_fraction=0.25,
        fifo=False,
        lockstep=True,
        max_seconds=60.0,
    )
    table = read_demo(out)
    assert table.meta["clean_stop"] is True, table.meta.get("stop_reason")
    steps = np.diff(table.t_s)
    # t_s is the KRC's time stamp: exactly one cycle per row, whatever the wall clock did
    np.testing.assert_allclose(steps, 0.005, atol=2e-6)
    demo_s = table.t_s[-1] - table.t_s[0]
    assert demo_s > 3.0
    assert report["answer_rate"] == 1.0
    # the hand really guided the arm: the tip moved along the contour's leading quarter (~37 mm)
    path = np.sum(np.linalg.norm(np.diff(table.points_mm, axis=0), axis=1))
    assert 25.0 < path < 80.0


class _StallingRemote(FriRemote):
    """A remote whose process stalls once, before it reads one measurement: longer than a lock-step KRC with
    injected faults waits for an answer (0.25 s), as a process descheduled on a busy machine may."""

    def __init__(self, stall_before: int, stall_s: float = 0.4) -> None:
        super().__init__(0)
        self.stall_before, self.stall_s, self.n_exchanges = stall_before, stall_s, 0
        self.stalled = threading.Event()

    def exchange(self, timeout_s: float = 0.1):
        self.n_exchanges += 1
        if self.n_exchanges == self.stall_before:
            self.stalled.wait(self.stall_s)  # the injected stall itself (nothing sets it): not a wait for an outcome
        return super().exchange(timeout_s)


def _demo(out, remote: FriRemote | None):
    remote = remote or FriRemote(0)
    with remote, KrcProcess(remote.port, cycle_ms=5.0, seed=4, contour_fraction=0.08, lockstep=True) as krc:
        record_robot_demo(
            out,
            seconds=60.0,
            until_finished=True,
            close_krc=True,
            synthetic=True,
            remote=remote,
            connect_timeout_s=60.0,
            packet_timeout_s=LOCKSTEP_STALL_S,
        )
        return read_demo(out), krc.wait(20.0)


def test_a_stalled_remote_changes_nothing_on_the_simulated_clock(tmp_path, monkeypatch):
    """Without injected faults the lock-step KRC waits for every answer (``LOCKSTEP_STALL_S``): a remote
    that stalls for longer than the faulted wait still answers in time, and the data are a quiet run's.

    The quiet run answers from the native cycle (where built), the stalled one from the Python remote,
    whose ``exchange`` the stall is injected into: the two give the same rows."""
    quiet, quiet_report = _demo(tmp_path / "quiet.tsv", None)
    monkeypatch.setenv("STUDY_FRI_NATIVE", "0")
    stalling = _StallingRemote(stall_before=300)
    stalled, stalled_report = _demo(tmp_path / "stalled.tsv", stalling)
    assert stalling.n_exchanges > 300  # the stall happened inside the recording
    assert quiet_report["answer_rate"] == stalled_report["answer_rate"] == 1.0
    assert stalled_report["n_cmd_late"] == 0 and stalled_report["miss_counter"] == 0
    assert stalled_report["q_final_rad"] == quiet_report["q_final_rad"]
    assert stalled.meta["clean_stop"] is True, stalled.meta.get("stop_reason")
    np.testing.assert_array_equal(stalled.t_s, quiet.t_s)
    np.testing.assert_array_equal(stalled.points_mm, quiet.points_mm)
