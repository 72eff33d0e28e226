"""Set-ups the simulator tests share."""

import numpy as np
import pytest

from study.devices.fri.codec import CmdData, CmdFlags
from study.protocol import default_protocol_path, load_protocol
from study.sim.krc.krc import KrcConfig, VirtualKrc
from study.sim.krc.options import build_script
from study.sim.participant import ParticipantTraits


@pytest.fixture(scope="module")
def proto():
    return load_protocol(default_protocol_path())


@pytest.fixture
def guided_krc(proto):
    """``make(seed)`` -> ``(krc, start)``: a lock-step virtual KRC of the paper's protocol (5 ms cycle) whose
    scripted hand traces a fifth of the contour, and the remote's friStart in gravity compensation (joint
    impedance, zero stiffness) as a command packet."""

    def make(seed: int) -> tuple[VirtualKrc, CmdData]:
        config = KrcConfig(
            cycle_s=0.005,
            tool_length_m=proto.tool.shaft_length_mm / 1000.0,
            q_home_rad=tuple(np.radians(proto.robot.home_deg).tolist()),
            rcm_m=tuple((proto.rcm.point_mm / 1000.0).tolist()),
            lockstep=True,
            krl=proto.robot.krl,
        )
        krc = VirtualKrc(config, build_script(proto, ParticipantTraits(), seed=seed, contour_fraction=0.2))
        krl = proto.robot.krl
        request = np.zeros(16, dtype=np.int64)
        request[krl.request_index - 1], request[krl.scheme_index - 1] = krl.request_start, krl.scheme_joint_impedance
        return krc, CmdData(cmd_flags=CmdFlags.JNTPOS | CmdFlags.JNTSTIFF, jnt_pos=krc.arm.q, krl_int=request)

    return make
