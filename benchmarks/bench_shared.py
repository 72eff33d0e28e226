"""Shared control: the cost of one adaptation and of the controller step with adaptation (issue 20).

Targets: one adaptation of a 1,000-step trajectory (``condition_on_via_points``) <= 5 ms, so that it
fits between two tracker frames, beside a dense Gaussian-process conditioning on the full grid with
numpy/scipy (the peer: mean and full posterior covariance, per axis); the whole operator request
(conditioning + the feasibility check along the changed stretch) is timed too, without a target
(it runs in the operator's thread, not in the control loop).  The controller step of
:class:`~study.robot.shared.SharedControl` during a blend <= 1.2x the plain
:func:`~study.robot.control.control_step` (with its forward kinematics and integration).

Run: ``python benchmarks/run.py shared`` or ``main(quick=True)``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg

from study.learning import GaussianTrajectory, condition_on_via_points
from study.learning.adapt import correlation_time_s, wendland
from study.protocol import load_protocol
from study.robot import LWR4, ControllerSettings, SharedControl, chain_state, control_step

ADAPT_TARGET_MS = 5.0
STEP_RATIO_TARGET = 1.2


def _trajectory(proto, n: int = 1000, duration_s: float = 20.0) -> GaussianTrajectory:
    c = proto.contour.sample(600)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    tau = np.linspace(0.0, 1.0, n)
    s = (10 * tau**3 - 15 * tau**4 + 6 * tau**5) * arc[-1]
    X = np.column_stack([np.interp(s, arc, c[:, k]) for k in range(3)])
    cov = np.broadcast_to(np.diag([4.0, 4.0, 2.0]), (n, 3, 3)).copy()
    return GaussianTrajectory(tau * duration_s, X, cov)


def _best_ms(fn, n: int, repeat: int = 5) -> float:
    """Best of ``repeat`` loops of ``n`` calls, process CPU time per call (ms): the machine is shared."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t0) / n)
    return best * 1e3


def dense_gp(traj: GaussianTrajectory, t_v: np.ndarray, p_v: np.ndarray, sd: np.ndarray, ell: float):
    """The peer: a dense GP per axis on the full grid, posterior mean and covariance (m x m) with scipy."""
    t = traj.t_s
    K = wendland(np.abs(t[:, None] - t[None, :]) / ell)
    idx = np.searchsorted(t, t_v)
    mean = traj.mean_mm.copy()
    covs = []
    for j in range(3):
        s2 = traj.cov_mm2[:, j, j]
        Kj = np.sqrt(s2)[:, None] * K * np.sqrt(s2)[None, :]
        Kvv = Kj[np.ix_(idx, idx)] + np.diag(sd**2)
        Ktv = Kj[:, idx]
        cho = scipy.linalg.cho_factor(Kvv)
        mean[:, j] += Ktv @ scipy.linalg.cho_solve(cho, p_v[:, j] - traj.mean_mm[idx, j])
        covs.append(Kj - Ktv @ scipy.linalg.cho_solve(cho, Ktv.T))
    return mean, covs


def main(quick: bool = False) -> None:
    proto = load_protocol()
    robot = LWR4(proto.tool.shaft_length_mm / 1000.0)
    traj = _trajectory(proto)
    ell = correlation_time_s(traj)
    n_rep = 20 if quick else 100
    rows = []
    rng = np.random.default_rng(0)
    for n_v in (1, 3, 5):
        t_v = np.sort(rng.uniform(2.0, 18.0, n_v))
        p_v = np.array([traj.mean_mm[np.searchsorted(traj.t_s, t)] for t in t_v]) + rng.normal(0, 2.0, (n_v, 3))
        sd = np.full(n_v, 0.5)
        ours = _best_ms(lambda: condition_on_via_points(traj, t_v, p_v, sd), n_rep)
        peer = _best_ms(lambda: dense_gp(traj, t_v, p_v, sd, ell), max(n_rep // 10, 3))
        rows.append(
            (
                f"one adaptation, 1000 steps, {n_v} via-point(s)",
                f"<= {ADAPT_TARGET_MS:g} ms",
                f"{ours:.3f} ms",
                f"dense GP (numpy/scipy) {peer:.1f} ms",
                "ok" if ours <= ADAPT_TARGET_MS else "MISSED",
            )
        )

    rcm, q0 = np.asarray(proto.rcm.point_mm), np.radians(proto.robot.home_deg)
    settings = ControllerSettings()

    def request_ms() -> float:
        best = np.inf
        for _ in range(3 if quick else 5):
            ctl = SharedControl(traj, rcm, q0, robot=robot, settings=settings)
            for _ in range(200):
                ctl.step()
            p = traj.mean_mm[np.searchsorted(traj.t_s, 5.0)] + [1.5, -1.0, 0.0]
            t0 = time.process_time()
            rec = ctl.add_via_point(5.0, p, 0.5)
            best = min(best, time.process_time() - t0)
            assert rec.accepted, rec.reason
        return best * 1e3

    rows.append(
        ("operator request (adaptation + feasibility check)", "(operator thread)", f"{request_ms():.1f} ms", "", "")
    )

    # the controller step: SharedControl during a blend vs control_step with its kinematics and integration
    n_steps = 300 if quick else 1000  # within one blend (0.3 s of phase at 1 ms)

    def shared_steps() -> float:
        c = SharedControl(traj, rcm, q0, robot=robot, settings=settings)
        for _ in range(100):
            c.step()
        phi = c.phase_s + 2.0
        c.add_via_point(phi, traj.mean_mm[np.searchsorted(traj.t_s, phi)] + 1.0, 0.5)
        c.step()  # picks the change up: the blend runs from here on
        t0 = time.process_time()
        for _ in range(n_steps - 1):
            c.step()
        return (time.process_time() - t0) / (n_steps - 1)

    ctl = SharedControl(traj, rcm, q0, robot=robot, settings=settings)
    xd = traj.mean_mm[10] / 1000.0
    vd = np.array([0.005, 0.0, 0.0])
    rcm_m = rcm / 1000.0

    def plain_steps() -> float:
        q = ctl.q.copy()
        t0 = time.process_time()
        for _ in range(n_steps):
            st = chain_state(q, robot.tool_length_m)
            res = control_step(q, xd, vd, rcm_m, robot, settings, state=st)
            q = np.clip(q + res.qd * settings.period_s, -robot.position_limits_rad, robot.position_limits_rad)
        return (time.process_time() - t0) / n_steps

    shared_us = min(shared_steps() for _ in range(5)) * 1e6
    plain_us = min(plain_steps() for _ in range(5)) * 1e6
    ratio = shared_us / plain_us
    rows.append(
        (
            "controller step with adaptation (in a blend)",
            f"<= {STEP_RATIO_TARGET:g}x plain",
            f"{ratio:.2f}x",
            f"{shared_us:.1f} us vs plain control_step {plain_us:.1f} us",
            "ok" if ratio <= STEP_RATIO_TARGET else "MISSED",
        )
    )

    w = [max(len(str(r[i])) for r in rows) for i in range(5)]
    head = ("measurement", "target", "measured", "peer / reference", "")
    w = [max(a, len(b)) for a, b in zip(w, head, strict=True)]
    print("  ".join(h.ljust(n) for h, n in zip(head, w, strict=True)))
    for r in rows:
        print("  ".join(str(c).ljust(n) for c, n in zip(r, w, strict=True)))
    print(f"(trajectory: {len(traj.t_s)} samples over {traj.t_s[-1]:g} s, correlation time {ell:.2f} s; CPU time)")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    main(quick="--quick" in sys.argv)
