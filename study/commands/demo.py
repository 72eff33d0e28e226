"""``study demo``: a whole simulated study, end to end, into a participants/ tree.

Stages wired so far: enrolment with counterbalanced modality order, and demonstrations of both
modalities from the simulated-participant model sampled at each device's rate.  Later stages
(calibration, device protocols, TLX, learning, reproduction, report) are added as they are built.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from study.data import DemoWriter, Participant, demo_path, write_participants
from study.data.demo import utc_now_iso
from study.protocol import Protocol, default_protocol_path, load_protocol
from study.sim.participant import ParticipantTraits, demonstrate

DEFAULT_OUT = Path("study-output")


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    p = sub.add_parser("demo", help="run a whole simulated study end to end (the README's main job)")
    p.add_argument("--participants", type=int, default=10, help="number of simulated participants (default 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulated study (default 0)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default ./{DEFAULT_OUT})")
    p.add_argument("--protocol", default=str(default_protocol_path()), help="protocol file (default: the paper's study)")
    p.set_defaults(func=_run)


def _rate_hz(proto: Protocol, modality_devices: tuple[str, ...]) -> float:
    if "robot" in modality_devices:
        return 1000.0 / proto.robot.fri_cycle_ms
    return proto.tracker.rate_hz


def run_demo(out: Path, n_participants: int, seed: int, proto: Protocol) -> Path:
    """Write a simulated study into ``out/participants``; returns that data root."""
    root = out / "participants"
    if root.exists() and any(root.iterdir()):
        from study.errors import StudyError

        raise StudyError(f"{root} already holds data; choose another --out folder (data is never overwritten)")
    rng = np.random.default_rng(seed)
    contour = proto.contour.sample(600)
    ids = proto.modality_ids
    participants = []
    for i in range(n_participants):
        order = ids if i % 2 == 0 else tuple(reversed(ids))
        participants.append(
            Participant(
                participant_id=f"sub-{i + 1:02d}",
                age=int(rng.integers(24, 32)),
                sex="f" if rng.random() < 0.2 else "m",
                handedness="right",
                consent=True,
                modality_order=order,
                synthetic=True,
                enrolled_utc=utc_now_iso(),
            )
        )
    write_participants(root, participants)
    for p in participants:
        traits = ParticipantTraits.sample(rng)
        for mid in p.modality_order:
            modality = proto.modality(mid)
            rate = _rate_hz(proto, modality.devices)
            noise = proto.tracker.noise_rms_mm / np.sqrt(3) if "tracker" in modality.devices else 0.02
            for k in range(1, modality.repetitions + 1):
                motion = demonstrate(contour, proto.rcm.point_mm, traits, modality.name, rng, repetition=k)
                t = np.arange(0.0, motion.duration_s, 1.0 / rate)
                tip, _ = motion.at(t)
                tip = tip + rng.normal(scale=noise, size=tip.shape)
                meta = {
                    "modality": mid,
                    "source_device": "simulated participant model (no device protocol yet)",
                    "rate_hz": rate,
                    "frame": "base",
                    "calibration": "ground truth (simulated)",
                    "synthetic": True,
                }
                with DemoWriter(demo_path(root, p.participant_id, mid, k), ("t_s", "x_mm", "y_mm", "z_mm", "valid"), meta) as w:
                    for ti, pi in zip(t, tip):
                        w.write_row((ti, pi[0], pi[1], pi[2], 1))
    return root


def _run(args: argparse.Namespace) -> int:
    proto = load_protocol(args.protocol)
    root = run_demo(args.out, args.participants, args.seed, proto)
    print(f"simulated study written to {root} ({args.participants} participants, synthetic data)")
    return 0
