"""The virtual KRC's in-place measurement datagram against the codec's pack_msr, every cycle of a demo."""

import numpy as np

from study.devices.fri.codec import CmdData, CmdFlags, FriControl, FriState, pack_cmd, pack_msr, unpack_cmd
from study.protocol import default_protocol_path, load_protocol
from study.sim.krc.krc import KrcConfig, VirtualKrc
from study.sim.krc.options import build_script
from study.sim.participant import ParticipantTraits


def test_in_place_datagram_is_pack_msr_of_the_measurement_every_cycle():
    proto = load_protocol(default_protocol_path())
    config = KrcConfig(
        cycle_s=0.005,
        tool_length_m=proto.tool.shaft_length_mm / 1000.0,
        q_home_rad=tuple(np.radians(proto.robot.home_deg).tolist()),
        rcm_m=tuple((proto.rcm.point_mm / 1000.0).tolist()),
        lockstep=True,
        krl=proto.robot.krl,
    )
    krc = VirtualKrc(config, build_script(proto, ParticipantTraits(), seed=3, contour_fraction=0.2))
    krl = proto.robot.krl
    rng = np.random.default_rng(0)
    start = np.zeros(16, dtype=np.int64)
    start[krl.request_index - 1], start[krl.scheme_index - 1] = krl.request_start, krl.scheme_joint_impedance
    gravity_comp = CmdData(cmd_flags=CmdFlags.JNTPOS | CmdFlags.JNTSTIFF, jnt_pos=krc.arm.q.copy(), krl_int=start)
    wire = pack_cmd(gravity_comp)
    states, qualities, moved = set(), set(), 0
    for k in range(1500):
        t = k * config.cycle_s
        cmd = unpack_cmd(wire) if rng.random() > 0.05 else None  # now and then no answer: the stats move
        q_before = krc.arm.q.copy()
        krc._krl_step(t, cmd)
        krc._arm_step(cmd)
        moved += not np.array_equal(q_before, krc.arm.q)
        seq, refl = (k + 1) & 0xFFFF, (k * 7) & 0xFFFF
        expected = pack_msr(krc.measurement(seq, refl, t))
        assert krc.measurement_datagram(seq, refl, t) == expected, f"cycle {k}"
        states.add(krc.state)
        qualities.add(int(krc.stats.quality))
        krc.stats.close_cycle(cmd is not None, 1e-4 + 1e-4 * rng.random() if cmd is not None else None)
    # the comparison saw the KRC commanding in gravity compensation, the arm guided, the quality changing
    assert FriState.CMD in states and krc.control is FriControl.JNT_IMP
    assert moved > 500 and len(qualities) >= 2
