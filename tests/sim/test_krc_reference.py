"""The virtual KRC's per-cycle code against its first formulation, bit for bit.

The references below are the arm as it was written with numpy arrays and the statistics as they
summarised their window from scratch every cycle (kept here, not in the package): the float arm
must give exactly the joint positions and velocities, tip velocities, hand forces and measured
flange frame and Jacobian of a demonstration, every cycle, and the running window exactly the
latency, jitter and quality.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from study.devices.fri.codec import FriQuality, pack_cmd, unpack_cmd
from study.robot.kinematics import LWR4, POSITION_LIMITS_RAD, VELOCITY_LIMITS_RAD_S, chain_state
from study.robot.rcm import perpendicular_basis, rcm_offset
from study.sim.krc.arm import SimulatedArm, initial_configuration
from study.sim.krc.options import build_script
from study.sim.krc.stats import CommStats
from study.sim.participant import ParticipantTraits


# --- the numpy reference ------------------------------------------------------------------------------
def _task(model, q, rcm_m):
    s = chain_state(q, model.tool_length_m)
    tip = s.tip_m
    J_tip = s.position_jacobian(tip)
    if rcm_m is None:
        return tip, J_tip, s, np.zeros((0, 7)), np.zeros(0)
    a = s.axis
    e, d = rcm_offset(rcm_m, tip, a)
    ex, ey, ez = e.tolist()
    basis = perpendicular_basis(a)
    (ux, uy, uz), (wx, wy, wz) = basis.tolist()
    e_rcm = np.array([ux * ex + uy * ey + uz * ez, wx * ex + wy * ey + wz * ez])
    J_rcm = basis @ J_tip + d * (np.array([[wx, wy, wz], [-ux, -uy, -uz]]) @ s.joint_axes.T)
    return tip, J_tip, s, J_rcm, e_rcm


def _solve(A, b, damping=1e-4):
    AAt = A @ A.T
    AAt.flat[:: AAt.shape[0] + 1] += damping**2
    return A.T @ np.linalg.solve(AAt, b)


def reference_initial_configuration(model, q_home, tip_m, rcm_m, iterations=300, tol_m=1e-6):
    q = np.asarray(q_home, dtype=float).copy()
    for _ in range(iterations):
        tip, J_tip, _, J_rcm, e_rcm = _task(model, q, rcm_m)
        e_tip = tip_m - tip
        err = max(float(np.linalg.norm(e_tip)), float(np.linalg.norm(e_rcm)) if e_rcm.size else 0.0)
        if err < tol_m:
            break
        A = np.vstack([J_tip, J_rcm])
        b = np.concatenate([e_tip, e_rcm])
        q = np.clip(q + _solve(A, b, 1e-3), -POSITION_LIMITS_RAD, POSITION_LIMITS_RAD)
    return q


class ReferenceArm:
    def __init__(self, model, q0, rcm_m, params):
        self.model, self.q, self.rcm_m, self.params = model, np.array(q0, dtype=float), rcm_m, params
        self.qd, self.tip_velocity, self.hand_force = np.zeros(7), np.zeros(3), np.zeros(3)
        self.n_capped = self.n_velocity_limited = self.n_position_limited = 0

    def _limit(self, qd):
        ratio = float(np.max(np.abs(qd) / VELOCITY_LIMITS_RAD_S))
        if ratio > 1.0:
            self.n_velocity_limited += 1
            qd = qd / ratio
        return qd

    def _integrate(self, qd, dt):
        q = self.q + qd * dt
        clipped = np.clip(q, -POSITION_LIMITS_RAD, POSITION_LIMITS_RAD)
        if np.any(clipped != q):
            self.n_position_limited += 1
        self.qd = (clipped - self.q) / dt
        self.q = clipped

    def follow(self, q_cmd, dt):
        self._integrate(self._limit((np.asarray(q_cmd, dtype=float) - self.q) / dt), dt)
        self.tip_velocity, self.hand_force = np.zeros(3), np.zeros(3)

    def guide(self, hand_tip_m, hand_velocity_m_s, dt):
        p = self.params
        tip, J_tip, _, J_rcm, e_rcm = _task(self.model, self.q, self.rcm_m)
        v = self.tip_velocity
        force = p.hand_stiffness_n_m * (hand_tip_m - tip) + p.hand_damping_ns_m * (hand_velocity_m_s - v)
        norm = float(np.linalg.norm(force))
        if norm > p.max_hand_force_n:
            force *= p.max_hand_force_n / norm
            self.n_capped += 1
        self.hand_force = force
        v_new = (v + dt * force / p.effective_mass_kg) / (1.0 + dt * p.damping_ns_m / p.effective_mass_kg)
        A = np.vstack([J_tip, J_rcm])
        b = np.concatenate([v_new, p.rcm_gain_1_s * e_rcm])
        self._integrate(self._limit(_solve(A, b)), dt)
        self.tip_velocity = J_tip @ self.qd


class ReferenceScript:
    """The hand script's target as it was written on arrays."""

    def __init__(self, motion):
        self.t = motion.t_s - motion.t_s[0]
        self.tip = motion.tip_mm / 1000.0
        self.vel = np.gradient(self.tip, self.t, axis=0)

    def target(self, t_s):
        t = min(max(t_s, 0.0), self.t[-1])
        i = int(np.searchsorted(self.t, t))
        if i <= 0:
            return self.tip[0].copy(), self.vel[0].copy()
        if i >= len(self.t):
            return self.tip[-1].copy(), np.zeros(3)
        w = (t - self.t[i - 1]) / (self.t[i] - self.t[i - 1])
        p = (1 - w) * self.tip[i - 1] + w * self.tip[i]
        v = (1 - w) * self.vel[i - 1] + w * self.vel[i] if t_s < self.t[-1] else np.zeros(3)
        return p, v


def reference_flange(model, q):
    """Flange rotation, position and Jacobian (rows X Y Z RZ RY RX) of the numpy measurement."""
    st = chain_state(q, model.tool_length_m)
    flange_m = st.tip_m - st.axis * model.tool_length_m
    ax, ay, az = st.axis.tolist()
    Zt = st.joint_axes.T
    J = np.empty((6, 7))
    J[:3] = st.position_jacobian(st.tip_m) - model.tool_length_m * (
        np.array([[0.0, az, -ay], [-az, 0.0, ax], [ay, -ax, 0.0]]) @ Zt
    )
    J[3:] = Zt[::-1]
    return st.flange_rotation, flange_m, J


class ReferenceStats:
    """The window's latency, jitter and quality, summarised from scratch."""

    def __init__(self, cycle_s, window):
        self.cycle_s, self.window = cycle_s, window
        self.answered, self.latency = deque(maxlen=window), deque(maxlen=window)
        self.consecutive_misses = 0

    def close_cycle(self, answered, latency_s):
        self.answered.append(answered)
        self.latency.append(float(latency_s if latency_s is not None else 0.0) if answered else float("nan"))
        self.consecutive_misses = 0 if answered else self.consecutive_misses + 1

    def summary(self):
        lat = [v for v in self.latency if v == v]
        latency = math.fsum(lat) / len(lat) if lat else 0.0
        jitter = max(lat) - min(lat) if lat else 0.0
        rate = sum(self.answered) / self.window
        if rate < 0.80 or self.consecutive_misses >= 10:
            quality = FriQuality.UNACCEPTABLE
        elif rate < 0.95:
            quality = FriQuality.BAD
        elif rate < 0.99 or latency > 0.5 * self.cycle_s:
            quality = FriQuality.OK
        else:
            quality = FriQuality.PERFECT
        return rate, latency, jitter, quality


# --- the comparisons ----------------------------------------------------------------------------------
def _same_bits(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def _assert_same(arm, ref, k):
    for name in ("q", "qd", "tip_velocity", "hand_force"):
        assert _same_bits(getattr(arm, name), getattr(ref, name)), f"{name}, step {k}"
    assert (arm.n_velocity_limited, arm.n_position_limited) == (ref.n_velocity_limited, ref.n_position_limited)


@pytest.mark.parametrize("seed, pull_m, port", [(3, 0.0, True), (11, 0.12, True), (7, 0.0, False)])
def test_guiding_is_the_numpy_arm_bit_for_bit(proto, seed, pull_m, port):
    """A seeded participant's demonstration, 3,000 cycles of 5 ms; with ``pull_m`` the hand first pulls
    12 cm off the tip, so the force cap and the velocity limit act too; without ``port`` no RCM holds the
    shaft."""
    script = build_script(proto, ParticipantTraits(tremor_factor=2.0), seed=seed, contour_fraction=0.5)
    model = LWR4(proto.tool.shaft_length_mm / 1000)
    rcm = proto.rcm.point_mm / 1000 if port else None
    q0 = initial_configuration(model, np.radians(proto.robot.home_deg), script.start_m, rcm)
    np.testing.assert_array_equal(
        q0, reference_initial_configuration(model, np.radians(proto.robot.home_deg), script.start_m, rcm)
    )
    arm = SimulatedArm(model, q0, rcm)
    ref = ReferenceArm(model, q0, rcm, arm.params)
    hand = ReferenceScript(script.motion)
    dt = 0.005
    for k in range(3000):
        p, v = script.target(k * dt)
        p_ref, v_ref = hand.target(k * dt)
        assert _same_bits(p, p_ref) and _same_bits(v, v_ref), f"hand target, step {k}"
        if k < 100:
            p_ref = p_ref + pull_m
            p = p_ref.copy()
        arm.guide(p, v, dt)
        ref.guide(p_ref, v_ref, dt)
        _assert_same(arm, ref, k)
    if pull_m:
        assert ref.n_capped > 10 and ref.n_velocity_limited > 0
    # the arm really moved along the contour
    assert np.linalg.norm(arm.tip_m() - np.asarray(script.target(0.0)[0])) > 0.02


def test_following_is_the_numpy_arm_bit_for_bit():
    """Position control towards a target beyond the joint limits: velocity-limited, then clipped."""
    model = LWR4(0.3)
    target = np.radians([175.0, -130.0, 30.0, 125.0, -60.0, 10.0, 172.0])
    arm = SimulatedArm(model, np.zeros(7))
    ref = ReferenceArm(model, np.zeros(7), None, arm.params)
    for k in range(1500):
        arm.follow(target, 0.002)
        ref.follow(target, 0.002)
        _assert_same(arm, ref, k)
    assert ref.n_velocity_limited > 100 and ref.n_position_limited > 100


def test_the_krc_measures_the_numpy_flange_every_cycle(guided_krc):
    """The measurement's flange frame and Jacobian in a lock-step guided session equal the numpy formulas."""
    krc, start = guided_krc(5)
    config = krc.config
    wire = pack_cmd(start)
    ref = ReferenceArm(krc.model, krc.arm.q, krc.arm.rcm_m, krc.arm.params)
    hand = ReferenceScript(krc.script.motion)
    guided = 0
    for k in range(1200):
        cmd = unpack_cmd(wire)
        krc._krl_step(k * config.cycle_s, cmd)
        script_t = krc.script_t
        krc._arm_step(cmd)
        if krc.script_t != script_t:  # the hand guided the arm this cycle
            ref.guide(*hand.target(script_t), config.cycle_s)
            guided += 1
        else:
            ref.qd, ref.tip_velocity, ref.hand_force = np.zeros(7), np.zeros(3), np.zeros(3)
        _assert_same(krc.arm, ref, k)
        m = krc.measurement(k + 1, k, k * config.cycle_s)
        R, flange_m, J = reference_flange(krc.model, ref.q)
        frame = m.msr_cart_pos.reshape(3, 4)
        assert _same_bits(frame[:, :3], R) and _same_bits(frame[:, 3], flange_m), f"flange frame, cycle {k}"
        assert _same_bits(m.jacobian, J), f"Jacobian, cycle {k}"
        assert _same_bits(m.est_ext_tcp_ft[:3], ref.hand_force) and _same_bits(m.msr_jnt_pos, ref.q), f"cycle {k}"
        krc.stats.close_cycle(True, 1e-4)
    assert guided > 1000


@pytest.mark.parametrize("window", [10, 100])
def test_the_running_window_is_the_summary_from_scratch_bit_for_bit(window):
    """Latencies over many decades (fsum's exactness matters), runs of misses, equal latencies (ties of the
    maximum and minimum), 20 windows' worth of cycles."""
    rng = np.random.default_rng(window)
    stats, ref = CommStats(0.002, window), ReferenceStats(0.002, window)
    qualities = set()
    for k in range(20 * window):
        answered = bool(rng.random() < (0.3 if (k // window) % 4 == 3 else 0.97))
        latency = float(rng.choice([2.5e-4, 1e-3, 10.0 ** rng.uniform(-9, -1)]))
        stats.close_cycle(answered, latency if answered else None)
        ref.close_cycle(answered, latency)
        rate, lat, jitter, quality = ref.summary()
        assert (stats.answer_rate, stats.latency_s, stats.jitter_s, stats.quality) == (rate, lat, jitter, quality), k
        assert stats.latency_s.hex() == lat.hex() and stats.jitter_s.hex() == jitter.hex()
        qualities.add(quality)
    assert len(qualities) >= 3
