"""What the simulated Polaris sees: a scripted probe motion and a reference tool on the robot flange.

A :class:`TrackerScenario` is a pure function of the device frame number: :meth:`TrackerScenario.frame`
returns the same poses for the same frame in the simulator process and in a test that checks what
the real client read, so every comparison is against an independent recomputation of the truth.

The probe is traced by a simulated participant (:func:`study.sim.participant.demonstrate`, modality
M2) along the protocol's contour; ``stylus_pose_from_tip`` turns the true tip and shaft direction
into the marker pose ``stylus2tracker`` through the rig's ground truth.  Demonstrations follow each
other with rests at the start dot and the cycle repeats, so the simulator can run for hours; or
(``demo_mode="per_tstart"``, for simulated sessions) each ``TSTART:`` begins the next queued
demonstration of a given participant (:class:`SessionDemo`, :meth:`TrackerScenario.demo_frame`).  The
reference tool ``ref2tracker = base2tracker @ tcp2base(home) @ ref2tcp`` stays still.

Measurement effects, each configurable and seeded per frame:

* noise: isotropic Gaussian on the marker position (``noise_rms_mm`` is the 3-D RMS) and a small
  rotation jitter; the reported RMS marker error is drawn around ``0.6 * noise_rms_mm``;
* occlusion: episodes during which the probe is MISSING (scripted intervals and/or random ones);
* out of volume: scripted excursions during which the probe is lifted away from the camera beyond
  the far end of the measurement pyramid; the volume test itself is geometric (Polaris Vicra:
  557-1336 mm in front of the camera, Spectra/Vega: 950-2400 mm).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from study.devices.base import FrameStatus
from study.geometry import quaternion_from_matrix
from study.protocol import Protocol, load_protocol
from study.robot.kinematics import LWR4
from study.sim.participant import ParticipantTraits, demonstrate
from study.sim.rig import SimulatedRig, stylus_pose_from_tip

__all__ = [
    "MODELS",
    "DemoTrack",
    "ScenarioConfig",
    "SessionDemo",
    "ToolSample",
    "TrackerModel",
    "TrackerScenario",
    "in_volume",
    "rig_for_model",
]


@dataclass(frozen=True)
class TrackerModel:
    """A tracker model: its name, frame rate, firmware freeze tag and measurement pyramid."""

    name: str
    rate_hz: float
    freeze_tag: str  # the `Freeze Tag:` line of VER:0 (selects TX or BX in the client)
    volume_near_mm: float
    volume_far_mm: float
    half_angle_deg: float  # half opening angle of the pyramid (approximate, square section)


MODELS = {
    # Vicra: BX replies (its freeze tag is not on the client's TX list)
    "vicra": TrackerModel("Polaris Vicra", 20.0, " Polaris Vicra 007", 557.0, 1336.0, 22.0),
    # Vega: the client uses TX for " Polaris Vega 008"
    "vega": TrackerModel("Polaris Vega", 60.0, " Polaris Vega 008", 950.0, 2400.0, 23.0),
}


def in_volume(p_in_tracker_mm: np.ndarray, model: TrackerModel) -> bool:
    """Whether a point lies in the model's measurement pyramid (the camera looks along its -z)."""
    x, y, z = np.asarray(p_in_tracker_mm, dtype=float)
    depth = -z
    if not model.volume_near_mm <= depth <= model.volume_far_mm:
        return False
    half = depth * math.tan(math.radians(model.half_angle_deg))
    return abs(x) <= half and abs(y) <= half


_TRAIT_FIELDS = ("speed_factor", "precision_factor", "tremor_factor", "learning_rate")


def _normalise_traits(traits: Any) -> tuple[tuple[str, float], ...]:
    """``ParticipantTraits``, a mapping or ``[[name, value], ...]`` -> sorted ``((name, value), ...)``."""
    if isinstance(traits, ParticipantTraits):
        items = {name: getattr(traits, name) for name in _TRAIT_FIELDS}
    elif isinstance(traits, dict):
        items = dict(traits)
    else:
        try:
            items = {str(k): v for k, v in traits}
        except (TypeError, ValueError):
            raise ValueError(
                f"scenario traits: expected a mapping of {', '.join(_TRAIT_FIELDS)}, got {traits!r}"
            ) from None
    unknown = set(items) - set(_TRAIT_FIELDS)
    if unknown:
        raise ValueError(
            f"scenario traits: unknown field(s) {', '.join(sorted(unknown))}; known: {', '.join(_TRAIT_FIELDS)}"
        )
    out = []
    for name in sorted(items):
        value = float(items[name])
        if not math.isfinite(value) or value < 0 or (name != "learning_rate" and value == 0):
            raise ValueError(f"scenario traits: {name} must be a finite positive number, got {items[name]!r}")
        out.append((name, value))
    return tuple(out)


@dataclass(frozen=True)
class SessionDemo:
    """One ``per_tstart`` demonstration: its motion's seed, repetition and (optionally) the person.

    ``traits`` as in :attr:`ScenarioConfig.traits`; None uses the scenario's participant.
    """

    seed: int
    repetition: int = 1
    traits: tuple[tuple[str, float], ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "repetition", int(self.repetition))
        if self.repetition < 1:
            raise ValueError(f"demonstration repetition must be >= 1, got {self.repetition}")
        if self.traits is not None:
            object.__setattr__(self, "traits", _normalise_traits(self.traits))

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "repetition": self.repetition,
            "traits": None if self.traits is None else dict(self.traits),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SessionDemo:
        unknown = set(data) - {"seed", "repetition", "traits"}
        if unknown or "seed" not in data:
            raise ValueError(f"demonstration request: expected keys seed, repetition, traits; got {sorted(data)}")
        return cls(int(data["seed"]), int(data.get("repetition", 1)), data.get("traits"))


@dataclass(frozen=True, eq=False)
class DemoTrack:
    """The sampled truth of one ``per_tstart`` demonstration, at the tracker's rate.

    Attributes
    ----------
    stylus2tracker : ndarray, shape (n, 4, 4)
        The probe marker's true pose (mm), before measurement noise.
    tip_in_base_mm : ndarray, shape (n, 3)
    missing : ndarray of bool, shape (n,)
        Markers occluded (the participant model's ``DemoMotion.occluded_at``).
    """

    stylus2tracker: np.ndarray
    tip_in_base_mm: np.ndarray
    missing: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.stylus2tracker)


@dataclass(frozen=True)
class ScenarioConfig:
    """Everything that defines a scenario; JSON-serialisable so the simulator process can receive it.

    Attributes
    ----------
    model : str
        ``"vicra"`` (20 Hz, BX) or ``"vega"`` (60 Hz, TX).
    rate_hz : float or None
        Frame rate; None uses the model's.
    motion : str
        ``"trace"`` (a simulated participant traces the contour) or ``"static"`` (the probe rests on
        the start dot).
    seed : int
        Seeds the participant, the demonstrations and the per-frame noise.
    noise_rms_mm : float
        3-D RMS of the position noise.
    n_demos : int
        Demonstrations per cycle.
    rest_s : float
        Rest at the start dot before each demonstration.
    occlusions_s : list of [start, end]
        Scripted MISSING episodes, seconds since the simulator's epoch (frame ``first_frame``).
    occlusion_rate_per_s, occlusion_mean_s : float
        Random MISSING episodes (Poisson onsets, exponential durations) within each cycle.
    out_of_volume_s : list of [start, end]
        Scripted excursions beyond the far end of the volume.
    first_frame : int
        The frame number of the first frame.
    protocol : str or None
        Protocol file for the contour and RCM; None uses the paper's protocol.
    faults : list of [kind, n]
        Fault injection for tests: the n-th TX/BX reply of a connection (1-based) is sent with a
        corrupted CRC (``"bad_crc"``) or cut to half its length (``"truncate"``).
    demo_mode : {"cycle", "per_tstart"}
        ``cycle``: the scripted motion runs on the frame clock from the epoch (``motion``, ``n_demos``,
        ``rest_s``); ``per_tstart``: each ``TSTART:`` begins the next queued demonstration from its
        start (the probe rests on the start dot before it and on its last sample after it), so one
        recording is one demonstration aligned with its first frame.  The queue is ``demo_seeds``
        followed by the demonstrations queued at run time (:meth:`SimulatorHandle.queue_demo`).
    traits : mapping of str to float, or None
        The simulated participant (:class:`~study.sim.participant.ParticipantTraits` fields
        ``speed_factor``, ``precision_factor``, ``tremor_factor``, ``learning_rate``); None draws one
        from ``seed``.  Used by ``per_tstart`` demonstrations that do not bring their own.
    demo_seeds : list of int
        ``per_tstart``: the seed of each demonstration's motion, in order.
    demo_repetitions : list of int
        ``per_tstart``: the repetition number of each (practice effect); default 1, 2, ...
    contour_fraction : float
        ``per_tstart``: trace only this leading fraction of the contour (short tests).
    clock : {"wall", "lockstep"}
        ``wall``: the frame counter runs at ``rate_hz`` on the simulator's clock (a real tracker);
        ``lockstep``: it advances by one frame per TX/BX reply, so a client polling as fast as it can
        records faster than real time with correct frame numbers (simulated studies).
    """

    model: str = "vicra"
    rate_hz: float | None = None
    motion: str = "trace"
    seed: int = 7
    noise_rms_mm: float = 0.25
    n_demos: int = 3
    rest_s: float = 2.0
    occlusions_s: tuple[tuple[float, float], ...] = ()
    occlusion_rate_per_s: float = 0.0
    occlusion_mean_s: float = 0.4
    out_of_volume_s: tuple[tuple[float, float], ...] = ()
    first_frame: int = 1
    protocol: str | None = None
    faults: tuple[tuple[str, int], ...] = ()
    demo_mode: str = "cycle"
    traits: tuple[tuple[str, float], ...] | None = None
    demo_seeds: tuple[int, ...] = ()
    demo_repetitions: tuple[int, ...] = ()
    contour_fraction: float = 1.0
    clock: str = "wall"

    def __post_init__(self) -> None:
        if self.traits is not None:
            object.__setattr__(self, "traits", _normalise_traits(self.traits))
        object.__setattr__(self, "demo_seeds", tuple(int(v) for v in self.demo_seeds))
        object.__setattr__(self, "demo_repetitions", tuple(int(v) for v in self.demo_repetitions))
        if self.demo_mode not in ("cycle", "per_tstart"):
            raise ValueError(f"scenario demo_mode must be 'cycle' or 'per_tstart', got {self.demo_mode!r}")
        if self.clock not in ("wall", "lockstep"):
            raise ValueError(f"scenario clock must be 'wall' or 'lockstep', got {self.clock!r}")
        if self.demo_repetitions and len(self.demo_repetitions) != len(self.demo_seeds):
            raise ValueError(
                f"scenario demo_repetitions: {len(self.demo_repetitions)} values "
                f"for {len(self.demo_seeds)} demo_seeds; give one per seed or none"
            )
        if any(r < 1 for r in self.demo_repetitions):
            raise ValueError(f"scenario demo_repetitions must be >= 1, got {list(self.demo_repetitions)}")
        if not 0.05 <= self.contour_fraction <= 1.0:
            raise ValueError(f"scenario contour_fraction must be between 0.05 and 1, got {self.contour_fraction}")
        if self.model not in MODELS:
            raise ValueError(f"scenario model must be one of {', '.join(MODELS)}, got {self.model!r}")
        if self.motion not in ("trace", "static"):
            raise ValueError(f"scenario motion must be 'trace' or 'static', got {self.motion!r}")
        if self.rate_hz is not None and not 1.0 <= self.rate_hz <= 500.0:
            raise ValueError(f"scenario rate_hz must be between 1 and 500 Hz, got {self.rate_hz}")
        if self.noise_rms_mm < 0 or self.occlusion_rate_per_s < 0 or self.occlusion_mean_s <= 0:
            raise ValueError("scenario noise_rms_mm and occlusion_rate_per_s must be >= 0, occlusion_mean_s > 0")
        for name in ("occlusions_s", "out_of_volume_s"):
            for iv in getattr(self, name):
                if len(iv) != 2 or not iv[0] < iv[1]:
                    raise ValueError(f"scenario {name}: expected [start, end] intervals with start < end, got {iv!r}")
        for fault in self.faults:
            if len(fault) != 2 or fault[0] not in ("bad_crc", "truncate") or int(fault[1]) < 1:
                raise ValueError(f'scenario faults: expected ["bad_crc" | "truncate", n >= 1], got {fault!r}')
        if self.first_frame < 0:
            raise ValueError(f"scenario first_frame must be >= 0, got {self.first_frame}")

    @property
    def tracker_model(self) -> TrackerModel:
        return MODELS[self.model]

    @property
    def frame_rate_hz(self) -> float:
        return float(self.rate_hz or self.tracker_model.rate_hz)

    @property
    def participant_traits(self) -> ParticipantTraits | None:
        """``traits`` as a :class:`~study.sim.participant.ParticipantTraits` (None if not given)."""
        return None if self.traits is None else ParticipantTraits(**dict(self.traits))

    def queued_demos(self) -> list[SessionDemo]:
        """The ``per_tstart`` demonstrations given in the configuration, in order."""
        reps = self.demo_repetitions or tuple(range(1, len(self.demo_seeds) + 1))
        return [SessionDemo(seed, rep) for seed, rep in zip(self.demo_seeds, reps)]

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScenarioConfig:
        known = set(cls.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(
                f"scenario: unknown key(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(known))}"
            )
        data = dict(data)
        for name in ("occlusions_s", "out_of_volume_s"):
            if name in data:
                data[name] = tuple(tuple(float(v) for v in iv) for iv in data[name])
        if "faults" in data:
            data["faults"] = tuple((str(kind), int(n)) for kind, n in data["faults"])
        for name in ("demo_seeds", "demo_repetitions"):
            if name in data:
                data[name] = tuple(int(v) for v in data[name])
        return cls(**data)

    @classmethod
    def from_json(cls, text: str) -> ScenarioConfig:
        return cls.from_dict(json.loads(text))

    @classmethod
    def load(cls, path: str | Path) -> ScenarioConfig:
        """Read a scenario JSON file (keys as the attributes above)."""
        path = Path(path)
        try:
            return cls.from_json(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ValueError(f"{path}: scenario file not found") from None
        except (json.JSONDecodeError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a valid scenario: {exc}") from None


def rig_for_model(model: str) -> SimulatedRig:
    """The simulated rig with the camera where the model can see the phantom.

    The default rig's camera stands about 1 m from the phantom, inside a Vicra's pyramid (557-1336 mm);
    a Spectra/Vega measures from 950 mm, so for ``"vega"`` the camera is moved 600 mm further back
    along its optical axis (a calibration on that rig must use this rig's ground truth).
    """
    rig = SimulatedRig.default()
    if model != "vega":
        return rig
    tracker2base = rig.tracker2base.copy()
    tracker2base[:3, 3] += tracker2base[:3, 2] * 600.0  # +z of the tracker frame points back at the camera
    return replace(rig, tracker2base=tracker2base)


@dataclass(frozen=True, eq=False)
class ToolSample:
    """The truth of one tool in one frame, as the simulated tracker reports it.

    ``pose_mm`` is ``tool2tracker`` (4, 4) or None when MISSING; an OUT_OF_VOLUME tool keeps its
    pose (the client asks for transforms not normally reported, reply option 0x0800).
    """

    tool_id: str
    status: FrameStatus
    pose_mm: np.ndarray | None
    rms_mm: float
    quaternion: np.ndarray | None = None  # (w, x, y, z) of pose_mm's rotation, when computed already


@dataclass(eq=False)
class TrackerScenario:
    """A deterministic scripted scene: :meth:`frame` gives the tools' samples for a frame number."""

    config: ScenarioConfig = field(default_factory=ScenarioConfig)
    rig: SimulatedRig | None = None
    tools: tuple[str, ...] = ("probe", "reference")

    def __post_init__(self) -> None:
        if self.rig is None:
            self.rig = rig_for_model(self.config.model)
        self._segments: list[tuple[int, int]] = []  # cycle indices of each demonstration's motion

    def demo_frames(self, k: int, *, cycle: int = 0) -> range:
        """Frame numbers of the k-th demonstration (1-based) of a cycle, from leaving the start dot to the end dot.

        A session that starts the simulator and wants to record one whole demonstration waits for
        ``demo_frames(k).start`` on the simulator's clock (``SimulatorHandle.frame_time_s``).
        """
        _ = self._cycle
        if not 1 <= k <= len(self._segments):
            raise ValueError(
                f"demo_frames: k must be 1..{len(self._segments)} for this scenario (motion {self.config.motion!r})"
            )
        a, b = self._segments[k - 1]
        offset = self.config.first_frame + cycle * self.cycle_frames
        return range(offset + a, offset + b)

    @cached_property
    def protocol(self) -> Protocol:
        return load_protocol(self.config.protocol)

    @property
    def rate_hz(self) -> float:
        return self.config.frame_rate_hz

    @cached_property
    def _cycle(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stylus2tracker (n, 4, 4), tip_in_base (n, 3), random MISSING mask (n,)) for one cycle."""
        cfg = self.config
        rate = self.rate_hz
        contour = self.protocol.contour.sample(500)
        rcm = self.protocol.rcm.point_mm
        rng = np.random.default_rng([cfg.seed, 1])
        rest_n = max(1, int(round(cfg.rest_s * rate)))
        tips, dirs = [], []
        start_dir = (rcm - contour[0]) / np.linalg.norm(rcm - contour[0])
        if cfg.motion == "static":
            tips.append(np.repeat(contour[:1], max(rest_n, int(rate)), axis=0))
            dirs.append(np.repeat(start_dir[None], len(tips[-1]), axis=0))
        else:
            traits = ParticipantTraits.sample(rng)
            start = 0
            for k in range(cfg.n_demos):
                motion = demonstrate(contour, rcm, traits, "ar_assisted", rng, repetition=k + 1, rate_hz=rate)
                tips.append(np.repeat(motion.tip_mm[:1], rest_n, axis=0))
                dirs.append(np.repeat(motion.shaft_dir[:1], rest_n, axis=0))
                tips.append(motion.tip_mm)
                dirs.append(motion.shaft_dir)
                self._segments.append((start + rest_n, start + rest_n + len(motion.tip_mm)))
                start += rest_n + len(motion.tip_mm)
        tip = np.concatenate(tips)
        shaft = np.concatenate(dirs)
        roll = np.radians(20.0) * np.sin(np.arange(len(tip)) / rate * 0.3)
        stylus2tracker = stylus_pose_from_tip(tip, shaft, self.rig, roll)
        missing = np.zeros(len(tip), dtype=bool)
        if cfg.occlusion_rate_per_s > 0:
            t = 0.0
            duration = len(tip) / rate
            while True:
                t += rng.exponential(1.0 / cfg.occlusion_rate_per_s)
                if t >= duration:
                    break
                length = rng.exponential(cfg.occlusion_mean_s)
                missing[int(t * rate) : int((t + length) * rate) + 1] = True
        return stylus2tracker, tip, missing

    @property
    def cycle_frames(self) -> int:
        """Frames in one cycle of the scripted motion."""
        return len(self._cycle[0])

    @cached_property
    def ref2tracker(self) -> np.ndarray:
        """The reference tool on the flange at the robot's home pose, (4, 4) mm."""
        q = np.radians(self.protocol.robot.home_deg)
        tcp2base = LWR4().flange_pose(q)
        tcp2base[:3, 3] *= 1000.0  # kinematics is in metres; tracker poses are in mm
        return self.rig.base2tracker @ tcp2base @ self.rig.ref2tcp

    def time_s(self, frame_number: int) -> float:
        """Seconds since the simulator's epoch at which ``frame_number`` is measured."""
        return (frame_number - self.config.first_frame) / self.rate_hz

    def true_tip_in_base(self, frame_number: int) -> np.ndarray:
        """The true probe-tip position (3,) mm in {B} at ``frame_number`` (before any noise)."""
        _, tip, _ = self._cycle
        return tip[(frame_number - self.config.first_frame) % len(tip)].copy()

    def frame(self, frame_number: int) -> list[ToolSample]:
        """The samples of every tool (in :attr:`tools` order) for one frame (``cycle`` mode)."""
        stylus2tracker, _, random_missing = self._cycle
        i = (frame_number - self.config.first_frame) % len(stylus2tracker)
        return self._measure(frame_number, stylus2tracker[i], bool(random_missing[i]))

    # ------------------------------------------------------------------ per-TSTART demonstrations
    def participant(self) -> ParticipantTraits:
        """The scenario's simulated person: ``config.traits``, else drawn from ``config.seed``."""
        traits = self.config.participant_traits
        return traits if traits is not None else ParticipantTraits.sample(np.random.default_rng([self.config.seed, 1]))

    def demo_track(self, demo: SessionDemo) -> DemoTrack:
        """The true probe track of a ``per_tstart`` demonstration (cached per demonstration).

        The motion is :func:`study.sim.participant.demonstrate` on the protocol's contour (600
        samples, the leading ``contour_fraction``) for modality M2 (``ar_assisted``) with
        ``np.random.default_rng(demo.seed)`` at 200 Hz, as the simulated study draws it, sampled at
        the tracker's rate from its start to its end; the markers are MISSING where
        ``DemoMotion.occluded_at`` says so.
        """
        cache = self.__dict__.setdefault("_tracks", {})
        if demo in cache:
            return cache[demo]
        traits = ParticipantTraits(**dict(demo.traits)) if demo.traits is not None else self.participant()
        contour = self.protocol.contour.sample(600)
        contour = contour[: max(2, int(round(len(contour) * self.config.contour_fraction)))]
        motion = demonstrate(
            contour,
            self.protocol.rcm.point_mm,
            traits,
            "ar_assisted",
            np.random.default_rng(demo.seed),
            repetition=demo.repetition,
            rate_hz=200.0,
        )
        rate = self.rate_hz
        t = np.arange(0.0, motion.duration_s + 0.5 / rate, 1.0 / rate)
        t = t[t <= motion.duration_s + 1e-9]
        tip, shaft = motion.at(t)
        roll = np.radians(20.0) * np.sin(t * 0.3)
        track = DemoTrack(
            stylus_pose_from_tip(tip, shaft, self.rig, roll), tip, np.asarray(motion.occluded_at(t), dtype=bool)
        )
        if len(cache) > 64:
            cache.clear()
        cache[demo] = track
        return track

    def demo_frame(self, frame_number: int, start_frame: int, demo: SessionDemo | None) -> list[ToolSample]:
        """The samples of every tool for one frame of a ``per_tstart`` demonstration begun at ``start_frame``.

        Before ``start_frame`` the probe rests on the track's first sample, after its end on its
        last; with no demonstration (``demo`` None) it rests on the contour's start dot.
        """
        if demo is None:
            stylus2tracker, _, _ = self._static
            return self._measure(frame_number, stylus2tracker, False)
        track = self.demo_track(demo)
        i = frame_number - start_frame
        if 0 <= i < track.n_frames:
            return self._demo_block(demo, start_frame)[i]
        i = min(max(i, 0), track.n_frames - 1)
        return self._measure(frame_number, track.stylus2tracker[i], bool(track.missing[i]))

    def _demo_block(self, demo: SessionDemo, start_frame: int) -> list[list[ToolSample]]:
        """Every frame of a demonstration begun at ``start_frame``, measured at once (vectorised).

        The noise of the whole demonstration is drawn from one generator seeded with
        ``(seed, 3, start_frame)``: frame ``start_frame + i`` gets row ``i`` (for each tool: 3
        position and 3 rotation-jitter normals, then one for the reported RMS), so the block is a
        pure function of the demonstration and its start frame, like :meth:`frame`.
        """
        key = (demo, start_frame)
        cached = self.__dict__.get("_block")
        if cached is not None and cached[0] == key:
            return cached[1]
        cfg = self.config
        track = self.demo_track(demo)
        n, n_tools = track.n_frames, len(self.tools)
        rng = np.random.default_rng([cfg.seed, 3, start_frame & 0xFFFFFFFF])
        noise = rng.normal(size=(n, n_tools, 7))
        t = (start_frame + np.arange(n) - cfg.first_frame) / self.rate_hz
        scripted_missing = np.zeros(n, dtype=bool)
        for a, b in cfg.occlusions_s:
            scripted_missing |= (t >= a) & (t < b)
        lifted = np.zeros(n, dtype=bool)
        for a, b in cfg.out_of_volume_s:
            lifted |= (t >= a) & (t < b)
        per_tool = []
        for j, tool in enumerate(self.tools):
            if tool == "probe":
                poses = track.stylus2tracker.copy()
                far = self.config.tracker_model.volume_far_mm + 150.0
                poses[lifted, 2, 3] -= far + poses[lifted, 2, 3]
                missing = track.missing | scripted_missing
            else:
                poses = np.repeat(self.ref2tracker[None], n, axis=0)
                missing = np.zeros(n, dtype=bool)
            rms = np.abs(0.6 * cfg.noise_rms_mm * (1.0 + 0.2 * noise[:, j, 6]))
            if cfg.noise_rms_mm > 0:
                poses[:, :3, 3] += noise[:, j, :3] * cfg.noise_rms_mm / math.sqrt(3.0)
                jitter = Rotation.from_rotvec(noise[:, j, 3:6] * math.radians(0.02)).as_matrix()
                poses[:, :3, :3] = poses[:, :3, :3] @ jitter
            quats = quaternion_from_matrix(poses[:, :3, :3])
            per_tool.append((tool, poses, quats, rms, missing))
        block = []
        for i in range(n):
            row = []
            for tool, poses, quats, rms, missing in per_tool:
                if missing[i]:
                    row.append(ToolSample(tool, FrameStatus.MISSING, None, math.nan))
                    continue
                status = FrameStatus.OK if in_volume(poses[i, :3, 3], cfg.tracker_model) else FrameStatus.OUT_OF_VOLUME
                row.append(ToolSample(tool, status, poses[i], float(rms[i]), quats[i]))
            block.append(row)
        self.__dict__["_block"] = (key, block)
        return block

    @cached_property
    def _static(self) -> tuple[np.ndarray, np.ndarray, None]:
        contour = self.protocol.contour.sample(500)
        rcm = self.protocol.rcm.point_mm
        d = (rcm - contour[0]) / np.linalg.norm(rcm - contour[0])
        return stylus_pose_from_tip(contour[0], d, self.rig), contour[0], None

    def _measure(self, frame_number: int, probe_pose: np.ndarray, probe_missing: bool) -> list[ToolSample]:
        """What the camera reports for the probe's true pose in one frame (noise, volume, occlusions)."""
        cfg = self.config
        t = self.time_s(frame_number)
        rng = np.random.default_rng([cfg.seed, 2, frame_number & 0xFFFFFFFF])
        out = []
        for tool in self.tools:
            if tool == "probe":
                pose = probe_pose.copy()
                if any(a <= t < b for a, b in cfg.out_of_volume_s):
                    # lifted away from the camera, beyond the far end of the pyramid
                    pose[:3, 3] += np.array([0.0, 0.0, -1.0]) * (
                        self.config.tracker_model.volume_far_mm + 150.0 + pose[2, 3]
                    )
                missing = probe_missing or any(a <= t < b for a, b in cfg.occlusions_s)
            else:
                pose = self.ref2tracker.copy()
                missing = False
            noise = rng.normal(size=6)
            rms = abs(0.6 * cfg.noise_rms_mm * (1.0 + 0.2 * rng.normal()))
            if missing:
                out.append(ToolSample(tool, FrameStatus.MISSING, None, math.nan))
                continue
            if cfg.noise_rms_mm > 0:
                pose[:3, 3] += noise[:3] * cfg.noise_rms_mm / math.sqrt(3.0)
                jitter = Rotation.from_rotvec(noise[3:] * math.radians(0.02)).as_matrix()
                pose[:3, :3] = pose[:3, :3] @ jitter
            status = FrameStatus.OK if in_volume(pose[:3, 3], cfg.tracker_model) else FrameStatus.OUT_OF_VOLUME
            out.append(ToolSample(tool, status, pose, rms))
        return out
