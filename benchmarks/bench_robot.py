"""Robot: controller step, RCM solve, reproduction accuracy on the contour, PyBullet replay speed.

Targets (issue 4): one controller step (Jacobians, pseudo-inverse, null-space term) <= 50 us,
compared in the same run with the same step computed through PyBullet's ``calculateJacobian``;
on the protocol's contour at realistic speed e_tra max <= 0.1 mm and e_rcm max <= 0.5 mm with no
joint or velocity limit exceeded; the replay check >= 100x faster than real time.  The RCM solve
of the live AR loop (60 Hz, warm start from the previous frame) is timed too.

Issue 21: the step and a reproduction's cost per control period against the baseline commit's
code (``benchmarks/baseline.py``), measured in a child process that imports the baseline's
``study`` in the same run, and whether the two reproduce the contour to the same bits.

Run: ``python benchmarks/bench_robot.py [--quick] [--baseline REV | --baseline-path DIR]`` or
``main(quick=True)``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from study.protocol import load_protocol
from study.robot import LWR4, ControllerSettings, chain_state, control_step, reproduce, solve_rcm_ik
from study.robot.control import control_command
from study.robot.urdf import lwr4_urdf
from study.sim.scene import TIP_LINK, ReplayScene, SceneGeometry, check_run, render_replay

STEP_TARGET_US = 50.0
E_TRA_TARGET_MM = 0.1
E_RCM_TARGET_MM = 0.5
REALTIME_TARGET = 100.0


def contour_trajectory(proto, mean_speed_mm_s: float, n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    """The contour traced with a minimum-jerk time law at a mean speed (peak 1.875x)."""
    c = proto.contour.sample(600)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    tau = np.linspace(0.0, 1.0, n)
    s = (10 * tau**3 - 15 * tau**4 + 6 * tau**5) * arc[-1]
    X = np.column_stack([np.interp(s, arc, c[:, k]) for k in range(3)])
    return tau * arc[-1] / mean_speed_mm_s, X


def _time_us(fn, n: int, repeat: int = 5) -> float:
    """Best of ``repeat`` loops of ``n`` calls, in process CPU time per call (us).

    CPU time rather than wall time: the machine is shared, and waiting for a core is not the
    code's cost.  The replay rows print both.
    """
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t0) / n)
    return best * 1e6


class PyBulletStep:
    """The same control step with PyBullet's forward kinematics and ``calculateJacobian``."""

    def __init__(self, robot: LWR4, tmp: Path) -> None:
        import pybullet as pb

        self.pb = pb
        self.robot = robot
        urdf = tmp / "lwr4.urdf"
        urdf.write_text(lwr4_urdf(robot.tool_length_m), encoding="utf-8")
        self.client = pb.connect(pb.DIRECT)
        self.body = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=self.client)
        # the wrist point is lwr_link_6's origin; calculateJacobian takes the point in the URDF link
        # frame (measured: [0, 0, 0] gives the joint-origin Jacobian), getLinkState reports the COM
        self.wrist_link = 5
        self.wrist_com = np.array(pb.getDynamicsInfo(self.body, self.wrist_link, physicsClientId=self.client)[3])
        self.zeros = [0.0] * 7

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, ...]:
        """Tip, wrist, shaft axis and the two position Jacobians from PyBullet."""
        pb, c, b = self.pb, self.client, self.body
        ql = [float(v) for v in q]
        pb.resetJointStatesMultiDof(b, list(range(7)), [[v] for v in ql], physicsClientId=c)
        tip_state = pb.getLinkState(b, TIP_LINK, computeForwardKinematics=True, physicsClientId=c)
        wrist_state = pb.getLinkState(b, self.wrist_link, computeForwardKinematics=True, physicsClientId=c)
        tip = np.array(tip_state[0])
        R = np.array(pb.getMatrixFromQuaternion(tip_state[1])).reshape(3, 3)
        wR = np.array(pb.getMatrixFromQuaternion(wrist_state[1])).reshape(3, 3)
        wrist = np.array(wrist_state[0]) - wR @ self.wrist_com
        J = np.array(
            pb.calculateJacobian(b, TIP_LINK, [0.0, 0.0, 0.0], ql, self.zeros, self.zeros, physicsClientId=c)[0]
        )
        Jw = np.array(
            pb.calculateJacobian(b, self.wrist_link, [0.0, 0.0, 0.0], ql, self.zeros, self.zeros, physicsClientId=c)[0]
        )
        return tip, wrist, R[:, 2], J, Jw

    def step(
        self, q: np.ndarray, xd: np.ndarray, vd: np.ndarray, rcm: np.ndarray, settings: ControllerSettings
    ) -> np.ndarray:
        tip, wrist, axis, J, Jw = self.kinematics(q)
        qd, *_ = control_command(
            J, Jw, tip, wrist, axis, xd, vd, rcm, self.robot.wrist_to_tip_m, self.robot.velocity_limits_rad_s, settings
        )
        return qd

    def close(self) -> None:
        self.pb.disconnect(physicsClientId=self.client)


def bench_step(proto, robot: LWR4, n: int, tmp: Path) -> list[tuple[str, str, str]]:
    rcm = proto.rcm.point_mm / 1000.0
    settings = ControllerSettings()
    start = solve_rcm_ik(proto.contour.points_mm[0] / 1000.0, rcm, np.radians(proto.robot.home_deg), robot)
    q = start.q
    xd = proto.contour.points_mm[1] / 1000.0
    vd = np.array([0.01, 0.0, 0.0])
    ours = _time_us(lambda: control_step(q, xd, vd, rcm, robot, settings), n)
    peer = PyBulletStep(robot, tmp)
    try:
        theirs = _time_us(lambda: peer.step(q, xd, vd, rcm, settings), n)
        rng = np.random.default_rng(0)
        worst = 0.0
        for _ in range(50):  # the two compute the same command
            qq = q + rng.normal(scale=0.05, size=7)
            a = control_step(qq, xd, vd, rcm, robot, settings).qd
            b = peer.step(qq, xd, vd, rcm, settings)
            worst = max(worst, float(np.max(np.abs(a - b))))
        D = robot.wrist_to_tip_m
        kin_ours = _time_us(lambda: chain_state(q, robot.tool_length_m).tip_and_wrist_jacobians(D), n)
        kin_theirs = _time_us(lambda: peer.kinematics(q), n)
    finally:
        peer.close()
    fk = _time_us(lambda: chain_state(q, robot.tool_length_m), n)
    return [
        (
            "controller step, numpy (FK + J, J_w + DLS + null space)",
            f"{ours:.1f} us",
            f"<= {STEP_TARGET_US:.0f} us: {'PASS' if ours <= STEP_TARGET_US else 'FAIL'}",
        ),
        (
            "same step, pybullet calculateJacobian + getLinkState",
            f"{theirs:.1f} us",
            f"pybullet / numpy = {theirs / ours:.2f}",
        ),
        ("  commands agree (max |qd_numpy - qd_pybullet|)", f"{worst:.1e} rad/s", "50 configurations"),
        ("  kinematics only: numpy FK + both Jacobians", f"{kin_ours:.1f} us", f"pybullet: {kin_theirs:.1f} us"),
        ("  one-pass forward kinematics alone", f"{fk:.1f} us", ""),
    ]


def step_costs(quick: bool) -> dict:
    """CPU cost of the controller step and of a reproduction per control period, with the run's digest.

    Uses only what the baseline's ``study`` has too, so :func:`bench_against_baseline` can run it
    there.  The digest (sha256 of the joints, commands, tip and axis of both forms' runs) tells
    whether two versions reproduce the contour to the same bits.
    """
    import study

    proto = load_protocol()
    robot = LWR4(proto.tool.shaft_length_mm / 1000.0)
    rcm = proto.rcm.point_mm / 1000.0
    settings = ControllerSettings()
    start = solve_rcm_ik(proto.contour.points_mm[0] / 1000.0, rcm, np.radians(proto.robot.home_deg), robot)
    xd = proto.contour.points_mm[1] / 1000.0
    vd = np.array([0.01, 0.0, 0.0])
    out = {
        "study": str(Path(study.__file__).resolve().parent),
        "step_us": _time_us(lambda: control_step(start.q, xd, vd, rcm, robot, settings), 2000 if quick else 20000),
    }
    t, X = contour_trajectory(proto, 10.0)
    if quick:  # the first quarter of the contour
        t, X = t[: len(t) // 4], X[: len(t) // 4]
    digest = hashlib.sha256()
    for secondary in ("priority", "paper"):
        best = np.inf
        for _ in range(1 if quick else 3):
            c0 = time.process_time()
            run = reproduce(
                t,
                X,
                proto.rcm.point_mm,
                np.radians(proto.robot.home_deg),
                robot=robot,
                settings=ControllerSettings(secondary=secondary),
            )
            best = min(best, (time.process_time() - c0) / len(run.t_s))
        out[f"reproduce_{secondary}_us"] = best * 1e6
        for a in (run.q, run.qd, run.tip_mm, run.axis):
            digest.update(np.ascontiguousarray(a).tobytes())
    out["digest"] = digest.hexdigest()
    return out


def _best(rounds: list[dict]) -> dict:
    """Per timing (``*_us``) the smallest of the rounds; the other entries from the first round."""
    out = dict(rounds[0])
    for key in out:
        if key.endswith("_us"):
            out[key] = min(float(r[key]) for r in rounds)
    return out


def bench_against_baseline(quick: bool, rev: str, path: str | None) -> list[tuple[str, str, str]]:
    """The step and the reproduction per control period, today's code against the baseline commit's.

    The two alternate (baseline child, then this process; twice unless ``quick``) and each figure
    is the best of its rounds: the machine's load changes over a run, and a figure's best is its
    cost with the least interference.
    """
    from baseline import baseline_tree, env_for

    tree = baseline_tree(rev, path)
    argv = [sys.executable, str(Path(__file__).resolve()), "--step-costs", *(["--quick"] if quick else [])]
    then_rounds, now_rounds = [], []
    for _ in range(1 if quick else 2):
        child = subprocess.run(
            argv, env=env_for(tree), cwd=tempfile.gettempdir(), capture_output=True, text=True, check=False
        )
        if child.returncode != 0:
            raise RuntimeError(f"the baseline's step costs failed:\n{child.stderr.strip()[-2000:]}")
        then_rounds.append(json.loads(child.stdout.strip().splitlines()[-1]))
        now_rounds.append(step_costs(quick))
    then, now = _best(then_rounds), _best(now_rounds)
    if Path(then["study"]) != tree / "study":
        raise RuntimeError(f"the baseline child imported study from {then['study']}, not from {tree}")
    digests = {r["digest"] for r in then_rounds + now_rounds}
    same = "bit for bit the same runs" if len(digests) == 1 else "THE RUNS DIFFER"
    label = path or rev

    def ratio(key: str) -> str:
        return f"{then[key] / now[key]:.2f}x"

    return [
        (
            f"controller step, baseline {label} -> now (control_step with its FK)",
            f"{then['step_us']:.1f} us -> {now['step_us']:.1f} us",
            f"{ratio('step_us')} cheaper (CPU)",
        ),
        (
            "  reproduction per control period, priority form",
            f"{then['reproduce_priority_us']:.1f} us -> {now['reproduce_priority_us']:.1f} us",
            f"{ratio('reproduce_priority_us')} cheaper (CPU, whole reproduce())",
        ),
        (
            "  reproduction per control period, paper form",
            f"{then['reproduce_paper_us']:.1f} us -> {now['reproduce_paper_us']:.1f} us",
            f"{ratio('reproduce_paper_us')} cheaper; contour at 10 mm/s, both forms: {same}",
        ),
    ]


def bench_ik(proto, robot: LWR4, quick: bool) -> list[tuple[str, str, str]]:
    rcm = proto.rcm.point_mm / 1000.0
    t, X = contour_trajectory(proto, 10.0, n=400)
    frames = np.column_stack([np.interp(np.arange(0, t[-1], 1 / 60.0), t, X[:, k]) for k in range(3)]) / 1000.0
    if quick:
        frames = frames[:300]
    q = np.radians(proto.robot.home_deg)
    times, iters, feasible = [], [], 0
    for x in frames:
        t0 = time.perf_counter()
        res = solve_rcm_ik(x, rcm, q, robot)
        times.append(time.perf_counter() - t0)  # wall time per frame: what the live loop sees
        iters.append(res.iterations)
        feasible += res.feasible
        q = res.q
    us = np.array(times[1:]) * 1e6
    cold = [solve_rcm_ik(x, rcm, np.zeros(7), robot) for x in proto.contour.points_mm[:4] / 1000.0]
    t0 = time.perf_counter()
    for x in proto.contour.points_mm[:4] / 1000.0:
        solve_rcm_ik(x, rcm, np.zeros(7), robot)
    cold_ms = (time.perf_counter() - t0) / 4 * 1e3
    return [
        (
            f"RCM solve, warm start, 60 Hz along the contour ({len(frames)} frames)",
            f"p50 {np.median(us):.0f} us, p99 {np.percentile(us, 99):.0f} us, max {us.max():.0f} us",
            f"{feasible}/{len(frames)} feasible, {np.mean(iters):.1f} iterations avg, max {max(iters)}",
        ),
        (
            "RCM solve, cold start from q = 0 (singular)",
            f"{cold_ms:.1f} ms",
            f"{sum(r.feasible for r in cold)}/4 feasible (geometric seed)",
        ),
    ]


def bench_reproduction(proto, robot: LWR4, quick: bool) -> tuple[list[tuple[str, str, str]], object]:
    rows = []
    run_keep = None
    speeds = (10.0,) if quick else (6.5, 10.0, 20.0)
    for speed in speeds:
        t, X = contour_trajectory(proto, speed)
        for secondary in ("priority", "paper"):
            if quick and secondary == "paper":
                continue
            t0 = time.perf_counter()
            run = reproduce(
                t,
                X,
                proto.rcm.point_mm,
                np.radians(proto.robot.home_deg),
                robot=robot,
                settings=ControllerSettings(secondary=secondary),
            )
            wall = time.perf_counter() - t0
            ok = run.e_tra_max_mm <= E_TRA_TARGET_MM and run.e_rcm_max_mm <= E_RCM_TARGET_MM
            ok &= run.max_velocity_ratio(robot) <= 1.0 and not run.limit_events
            rows.append(
                (
                    f"contour {proto.contour.length_mm():.0f} mm at "
                    f"{speed:g} mm/s mean, {secondary} ({len(run.t_s)} steps)",
                    f"e_tra max {run.e_tra_max_mm:.2e} mm, e_rcm max {run.e_rcm_max_mm:.2e} mm",
                    f"peak qd {100 * run.max_velocity_ratio(robot):.0f} % of limit, limits hit "
                    f"{len(run.limit_events)}; {wall / len(run.t_s) * 1e6:.0f} us/step; "
                    f"{'PASS' if ok else ('(paper form, for comparison)' if secondary == 'paper' else 'FAIL')}",
                )
            )
            if speed == 10.0 and secondary == "priority":
                run_keep = run
    # sensitivity: an arm that follows the command 1 cycle late through a 5 ms servo lag (assumed values)
    t, X = contour_trajectory(proto, 10.0)
    lag = reproduce(
        t,
        X,
        proto.rcm.point_mm,
        np.radians(proto.robot.home_deg),
        robot=robot,
        settings=ControllerSettings(execution_delay_cycles=1, servo_time_constant_s=0.005),
    )
    rows.append(
        (
            "contour at 10 mm/s, arm 1 cycle late + 5 ms servo lag (assumed)",
            f"e_tra max {lag.e_tra_max_mm:.2e} mm, e_rcm max {lag.e_rcm_max_mm:.2e} mm",
            "the command is integrated open loop (FRI joint-position mode)",
        )
    )
    rows.append(
        ("paper's real robot (Fig. 8c)", "e_tra max 0.4 mm, e_rcm max 4.5 mm", "targets in simulation: 0.1 / 0.5 mm")
    )
    return rows, run_keep


def bench_replay(proto, run, tmp: Path) -> list[tuple[str, str, str]]:
    geometry = SceneGeometry.from_protocol(proto)
    c0 = time.process_time()
    rep = check_run(run, geometry, check_period_s=0.01)
    cpu_factor = rep.duration_s / max(time.process_time() - c0, 1e-9)
    rep1 = check_run(run, geometry, check_period_s=0.001)
    with ReplayScene(run.tool_length_m, geometry) as scene:
        t0 = time.perf_counter()
        render_replay(run, geometry, tmp / "replay.gif", fps=8.0, max_frames=24, scene=scene)
        per_frame = (time.perf_counter() - t0) / 24 * 1e3
    return [
        (
            f"replay check every 10 ms ({rep.n_checked} samples of a {rep.duration_s:.1f} s run)",
            f"{cpu_factor:.0f}x real time (CPU), {rep.realtime_factor:.0f}x (wall)",
            f">= {REALTIME_TARGET:.0f}x: {'PASS' if cpu_factor >= REALTIME_TARGET else 'FAIL'}; "
            f"{'ok' if rep.ok else 'PROBLEMS'}, FK dev {rep.fk_max_deviation_mm:.1e} mm",
        ),
        (
            f"replay check every 1 ms ({rep1.n_checked} samples)",
            f"{rep1.realtime_factor:.0f}x real time",
            f"{'ok' if rep1.ok else 'PROBLEMS'}",
        ),
        ("GIF frame (TinyRenderer 320x240)", f"{per_frame:.1f} ms/frame", "offscreen, no GPU"),
    ]


def _print_table(rows: list[tuple[str, str, str]]) -> None:
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"{'measurement':<{w0}}  {'value':<{w1}}  note")
    print("-" * (w0 + w1 + 40))
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:<{w1}}  {c}")


def main(quick: bool = False, baseline_rev: str | None = None, baseline_path: str | None = None) -> None:
    """Print the table; ``baseline_rev`` / ``baseline_path`` as ``--baseline`` / ``--baseline-path``."""
    from baseline import BASELINE_REV

    proto = load_protocol()
    robot = LWR4(proto.tool.shaft_length_mm / 1000.0)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = bench_step(proto, robot, 2000 if quick else 20000, tmp)
        rows += bench_against_baseline(quick, baseline_rev or BASELINE_REV, baseline_path)
        rows += bench_ik(proto, robot, quick)
        repro_rows, run = bench_reproduction(proto, robot, quick)
        rows += repro_rows
        rows += bench_replay(proto, run, tmp)
    _print_table(rows)
    print("step and kinematics rows: best-of-5 process CPU time per call; RCM solve: wall time per frame")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs of the same measurements")
    parser.add_argument("--baseline", default=None, help="the commit to compare the step with (default: issue 21's)")
    parser.add_argument("--baseline-path", default=None, help="a folder that holds the baseline's source instead")
    parser.add_argument("--step-costs", action="store_true", help=argparse.SUPPRESS)  # the baseline child
    args = parser.parse_args()
    if args.step_costs:
        print(json.dumps(step_costs(args.quick)))
    else:
        main(quick=args.quick, baseline_rev=args.baseline, baseline_path=args.baseline_path)
