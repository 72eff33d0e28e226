"""KUKA LWR 4+ over FRI 1.x: packet codec, remote client, the kinesthetic pose source, trajectory streaming.

See ``docs/fri.md`` for the wire format, the handshake and the fault behaviour.
"""

from study.devices.fri.codec import (
    CMD_SIZE,
    DEFAULT_REMOTE_PORT,
    MSR_SIZE,
    CmdData,
    CmdFlags,
    FriControl,
    FriQuality,
    FriState,
    MsrData,
    pack_cmd,
    pack_msr,
    unpack_cmd,
    unpack_msr,
)
from study.devices.fri.errors import FriError, FriGuardError, FriPacketError, FriTimeoutError
from study.devices.fri.remote import FriIntent, FriRemote, FriRobot, Measurement
from study.devices.fri.shared import SharedFriSummary, run_shared_over_fri
from study.devices.fri.source import FriSource, FriSourceSpec
from study.devices.fri.stream import StreamSummary, check_joint_trajectory, rcm_error_function, stream_joint_trajectory

__all__ = [
    "CMD_SIZE",
    "DEFAULT_REMOTE_PORT",
    "MSR_SIZE",
    "CmdData",
    "CmdFlags",
    "FriControl",
    "FriError",
    "FriGuardError",
    "FriIntent",
    "FriPacketError",
    "FriQuality",
    "FriRemote",
    "FriRobot",
    "FriSource",
    "FriSourceSpec",
    "FriState",
    "FriTimeoutError",
    "Measurement",
    "MsrData",
    "SharedFriSummary",
    "StreamSummary",
    "check_joint_trajectory",
    "pack_cmd",
    "pack_msr",
    "rcm_error_function",
    "run_shared_over_fri",
    "stream_joint_trajectory",
    "unpack_cmd",
    "unpack_msr",
]
