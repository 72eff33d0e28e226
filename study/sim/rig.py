"""Ground truth of the simulated rig: where the tracker, the headset and the tools really are.

The simulators (CAPI tracker, virtual KRC, headset) and the simulated calibration procedures all
draw from one :class:`SimulatedRig`, so that a calibration run on the simulated rig can be checked
against the truth, and a demonstration recorded through the calibrated chain lands where the
simulated participant really put the tip.  Frames follow ``docs/conventions.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from study.geometry import invert, make_transform

__all__ = ["SimulatedRig", "stylus_pose_from_tip"]


@dataclass(frozen=True, eq=False)
class SimulatedRig:
    """True transforms of the simulated rig (mm).

    Attributes
    ----------
    tracker2base : (4, 4)
        ^B_N T: the Polaris camera frame {N} in the robot base {B}.  The camera stands about 1 m
        from the phantom, looking at it from above and to the side.
    ref2tcp : (4, 4)
        ^T_R T: the reference marker {R} mounted on the robot flange {T}.
    tip_in_stylus_mm : (3,)
        ^S_P T translation: the probe tip in the probe's marker frame {S}.
    tracker2headset : (4, 4)
        The tracker frame in the HoloLens world frame {H}.
    """

    tracker2base: np.ndarray
    ref2tcp: np.ndarray
    tip_in_stylus_mm: np.ndarray
    tracker2headset: np.ndarray

    @classmethod
    def default(cls) -> SimulatedRig:
        """The rig used by every simulator unless a test builds its own."""
        # camera 1 m above and beside the phantom, its -z axis (NDI looks along -z) towards it
        phantom = np.array([-334.3, 523.5, 104.8])
        camera = phantom + np.array([350.0, 550.0, 750.0])
        look = phantom - camera
        z_axis = -look / np.linalg.norm(look)  # the tracker's +z points back at the camera
        x_axis = np.cross([0.0, 0.0, 1.0], z_axis)
        x_axis /= np.linalg.norm(x_axis)
        y_axis = np.cross(z_axis, x_axis)
        tracker2base = make_transform(np.column_stack([x_axis, y_axis, z_axis]), camera)
        ref2tcp = make_transform(
            Rotation.from_euler("xyz", [10.0, -5.0, 30.0], degrees=True).as_matrix(), [35.0, -20.0, 60.0]
        )
        tip_in_stylus = np.array([-2.1, 1.4, -158.6])
        headset2tracker = make_transform(
            Rotation.from_euler("zyx", [25.0, -10.0, 5.0], degrees=True).as_matrix(), [120.0, -300.0, -1400.0]
        )
        return cls(
            tracker2base=tracker2base,
            ref2tcp=ref2tcp,
            tip_in_stylus_mm=tip_in_stylus,
            tracker2headset=invert(headset2tracker),
        )

    @property
    def base2tracker(self) -> np.ndarray:
        return invert(self.tracker2base)


def stylus_pose_from_tip(
    tip_in_base_mm: np.ndarray, shaft_dir_in_base: np.ndarray, rig: SimulatedRig, roll_rad: float | np.ndarray = 0.0
) -> np.ndarray:
    """The probe-marker pose ``stylus2tracker`` that puts the probe tip at ``tip_in_base_mm``.

    The probe's shaft (from the tip towards the handle) is the stylus frame's +z axis, so that
    ``tip_in_stylus`` is about ``[0, 0, -L]``; ``roll_rad`` turns the marker about the shaft.

    Parameters
    ----------
    tip_in_base_mm : (3,) or (n, 3)
    shaft_dir_in_base : (3,) or (n, 3), unit vectors
    rig : SimulatedRig
    roll_rad : float or (n,)

    Returns
    -------
    stylus2tracker : (4, 4) or (n, 4, 4)
    """
    tip = np.atleast_2d(np.asarray(tip_in_base_mm, dtype=float))
    z = np.atleast_2d(np.asarray(shaft_dir_in_base, dtype=float))
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    helper = np.where(np.abs(z[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1)
    roll = np.broadcast_to(np.asarray(roll_rad, dtype=float), (len(tip),))
    R = R @ Rotation.from_rotvec(np.outer(roll, [0.0, 0.0, 1.0])).as_matrix()
    # R is the stylus orientation in {B}; the tip is at stylus origin + R @ tip_in_stylus
    origin = tip - np.einsum("nij,j->ni", R, rig.tip_in_stylus_mm)
    stylus2base = np.zeros((len(tip), 4, 4))
    stylus2base[:, :3, :3] = R
    stylus2base[:, :3, 3] = origin
    stylus2base[:, 3, 3] = 1.0
    out = rig.base2tracker @ stylus2base
    return out[0] if np.ndim(tip_in_base_mm) == 1 else out
