"""The virtual KRC's in-place measurement datagram against the codec's pack_msr, every cycle of a demo."""

import numpy as np

from study.devices.fri.codec import FriControl, FriState, pack_cmd, pack_msr, unpack_cmd


def test_in_place_datagram_is_pack_msr_of_the_measurement_every_cycle(guided_krc):
    krc, gravity_comp = guided_krc(3)
    config = krc.config
    rng = np.random.default_rng(0)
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
