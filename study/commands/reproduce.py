"""``study reproduce`` (a learned trajectory on the simulated LWR 4+ under the RCM, with the PyBullet
replay check and video) and ``study robot urdf`` (write the generated URDF)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from study.commands import args as types
from study.protocol import default_protocol_path, load_protocol


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    p = sub.add_parser(
        "reproduce",
        help="reproduce a learned trajectory on the simulated robot under the RCM and replay it in PyBullet",
        description="Run the null-space RCM controller (paper eqs. 13-15) at the protocol's control period on a "
        "learned (gmr.tsv) or given trajectory, check the replay in PyBullet (joint and velocity limits, "
        "self-collision, phantom, abdominal wall) and write reproduction/run-<k>.tsv/.json and replay-<k>.gif.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--gmr", type=types.existing_file, help="a gmr.tsv from the learning stage (t_s x_mm y_mm z_mm ...)"
    )
    src.add_argument(
        "--trajectory", type=types.existing_file, help="any TSV with t_s x_mm y_mm z_mm in the robot base frame"
    )
    p.add_argument(
        "--out",
        type=types.output_dir,
        help="the reproduction folder (default: <participant>/reproduction next to a --gmr file)",
    )
    p.add_argument(
        "--protocol", default=str(default_protocol_path()), help="protocol file (default: the paper's study)"
    )
    p.add_argument(
        "-k", "--run", type=types.positive_int, default=None, help="run number k (default: the next free one)"
    )
    video = p.add_mutually_exclusive_group()
    video.add_argument(
        "--replay", type=types.output_file, help="where to write the replay GIF (default <out>/replay-<k>.gif)"
    )
    video.add_argument("--no-replay", action="store_true", help="skip the video (the replay check still runs)")
    p.add_argument(
        "--record-every",
        type=types.positive_int,
        default=10,
        help="keep every n-th 1 ms control sample in the TSV (default 10)",
    )
    p.add_argument(
        "--secondary",
        choices=("priority", "paper"),
        default="priority",
        help="null-space RCM term: task-priority (default) or eq. (15) as printed",
    )
    p.add_argument(
        "--delay-cycles",
        type=types.non_negative_int,
        default=0,
        help="execution model: the simulated joints follow the command this many periods late (default 0)",
    )
    p.add_argument(
        "--servo-ms",
        type=types.non_negative_float,
        default=0.0,
        help="execution model: first-order joint servo time constant in ms (default 0 = exact)",
    )
    p.add_argument(
        "--robot",
        choices=("sim", "fri"),
        default="sim",
        help="sim (default): simulation and replay check only; fri: then, if the check passed, stream the joint "
        "commands to the robot over FRI (on the simulated rig, a virtual KRC: study sim robot --no-participant)",
    )
    p.add_argument(
        "--fri-port",
        type=types.port,
        default=None,
        help="UDP port this PC binds for FRI (default: the protocol's fri_port)",
    )
    p.add_argument(
        "--fifo",
        action="store_true",
        help="stream under SCHED_FIFO where the OS allows it (keeps the 1 ms cycle under load)",
    )
    shared = p.add_argument_group(
        "shared control",
        "online adaptation during the reproduction (docs/shared-control.md): the operator's inputs scripted here; "
        "needs --gmr (the learned covariance); writes <participant>/M3/run-<k>.tsv/.json",
    )
    shared.add_argument(
        "--shared-control",
        action="store_true",
        help="run the phase-based shared-control follower instead of the plain reproduction (no PyBullet replay)",
    )
    shared.add_argument(
        "--via-point",
        type=_via_point,
        action="append",
        default=[],
        metavar="PHASE_S:X,Y,Z[:SD]",
        help="a via-point at phase PHASE_S (s on the trajectory's time axis) through X,Y,Z mm in {B}, tolerance SD mm "
        "(default 1); requested --via-lead seconds of run time before its phase; repeatable",
    )
    shared.add_argument(
        "--via-lead",
        type=types.non_negative_float,
        default=1.0,
        help="how long before its phase a scripted via-point is requested (run time, s; default 1.0)",
    )
    shared.add_argument(
        "--hold-at",
        type=types.non_negative_float,
        action="append",
        default=[],
        metavar="RUN_S",
        help="hold (ramp the phase rate to 0) at this run time (s); repeatable",
    )
    shared.add_argument(
        "--resume-at",
        type=types.non_negative_float,
        action="append",
        default=[],
        metavar="RUN_S",
        help="resume (ramp the phase rate back to 1) at this run time (s); repeatable",
    )
    p.set_defaults(func=_reproduce)

    r = sub.add_parser("robot", help="the robot model (LWR 4+ URDF)")
    rsub = r.add_subparsers(dest="robot_command", metavar="ACTION", required=True)
    u = rsub.add_parser("urdf", help="write the LWR 4+ URDF generated from the kinematics (with the protocol's tool)")
    u.add_argument("--out", type=types.output_file, required=True, help="URDF file to write")
    u.add_argument("--protocol", default=str(default_protocol_path()), help="protocol file (tool shaft length)")
    u.add_argument("--tool-length-mm", type=types.positive_float, help="shaft length instead of the protocol's")
    u.set_defaults(func=_urdf)


def _via_point(text: str) -> tuple[float, tuple[float, float, float], float | None]:
    """``PHASE_S:X,Y,Z[:SD]`` -> (phase, point, sd)."""
    parts = text.split(":")
    try:
        if len(parts) not in (2, 3):
            raise ValueError
        phase = float(parts[0])
        xyz = tuple(float(v) for v in parts[1].split(","))
        sd = float(parts[2]) if len(parts) == 3 else None
        if len(xyz) != 3 or not all(np.isfinite([phase, *xyz])) or (sd is not None and not sd > 0):
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected PHASE_S:X,Y,Z[:SD] (e.g. 7.0:-340.5,540.2,103.0:0.5; SD > 0 in mm), got {text!r}"
        ) from None
    return phase, xyz, sd  # type: ignore[return-value]


def _next_run(out: Path) -> int:
    from study.robot.runfile import next_run_number

    return next_run_number(out)


def _reproduce(args: argparse.Namespace) -> int:
    from study.errors import StudyError
    from study.sim.scene_reproduce import reproduce_trajectory_file, settings_from_protocol

    proto = load_protocol(args.protocol)
    source = args.gmr or args.trajectory
    if not source.is_file():
        raise StudyError(f"{source}: file not found; pass a gmr.tsv (--gmr) or a trajectory TSV (--trajectory)")
    if args.shared_control:
        return _reproduce_shared(args, proto)
    if args.via_point or args.hold_at or args.resume_at:
        raise StudyError("--via-point, --hold-at and --resume-at need --shared-control")
    out = args.out
    if out is None:
        if args.gmr is None:
            raise StudyError("--out is required with --trajectory (the reproduction folder to write into)")
        out = args.gmr.resolve().parent.parent / "reproduction"  # <root>/sub-<id>/<modality>/gmr.tsv
    k = args.run or _next_run(out)
    if args.record_every < 1:
        raise StudyError(f"--record-every must be >= 1, got {args.record_every}")
    if args.robot == "fri":
        args.record_every = 1  # the robot gets every control sample
    replay: bool | Path = False if args.no_replay else (args.replay or True)
    try:
        settings = settings_from_protocol(
            proto,
            secondary=args.secondary,
            execution_delay_cycles=args.delay_cycles,
            servo_time_constant_s=args.servo_ms / 1000.0,
        )
    except ValueError as exc:
        raise StudyError(f"controller settings: {exc}") from None
    meta = {}
    if args.gmr is not None:
        meta = {"modality": args.gmr.resolve().parent.name, "participant_id": args.gmr.resolve().parent.parent.name}
    summary = reproduce_trajectory_file(
        source, out, proto, k=k, replay=replay, record_every=args.record_every, settings=settings, meta=meta
    )
    check = summary["check"]
    print(
        f"reproduced {source} -> {summary['run_tsv']} ({summary['n_steps']} "
        f"steps of {settings.period_s * 1000:g} ms, simulation; null-space term: {settings.equation})"
    )
    print(f"  e_tra max {summary['e_tra_max_mm']:.3g} mm (rms {summary['e_tra_rms_mm']:.3g} mm)")
    print(f"  e_rcm max {summary['e_rcm_max_mm']:.3g} mm (rms {summary['e_rcm_rms_mm']:.3g} mm)")
    print(
        f"  joint velocity: peak {100 * summary['max_velocity_ratio']:.1f} % of the limit, "
        f"{summary['velocity_saturated_steps']} saturated steps"
    )
    for line in summary["joint_limit_events"]:
        print(f"  joint limit: {line}")
    if not summary["completed"]:
        print(f"  STOPPED: {summary['stopped_reason']}")
    print(
        f"  replay check ({check['n_checked']} samples, {check['realtime_factor']:.0f}x real time): "
        f"{'ok' if check['ok'] else 'PROBLEMS'}; self-collision {'yes' if check['self_collision'] else 'no'}, "
        f"phantom {'yes' if check['phantom_collision'] else 'no'}, wall {'yes' if check['wall_collision'] else 'no'}"
    )
    for line in check["joint_limit_violations"] + check["velocity_limit_violations"] + check["contacts"]:
        print(f"    {line}")
    if summary["replay"]:
        print(f"  replay video: {summary['replay']}")
    ok = bool(summary["completed"] and check["ok"])
    if args.robot == "fri":
        if not ok:
            print("  not sent to the robot: the simulated run or its replay check failed (see above)")
            return 1
        return _send_over_fri(Path(summary["run_tsv"]), proto, settings, args)
    return 0 if ok else 1


def _send_over_fri(run_tsv: Path, proto, settings, args: argparse.Namespace) -> int:
    """Stream a checked run's joints to the robot in joint position control (guarded, ``docs/fri.md``).

    The record (``run-<k>-fri.json``) states the controller form the streamed joints were computed
    with and that the robot over FRI executed them (``docs/data-format.md``).
    """
    import numpy as np

    from study.data import JOINT_COLUMNS, read_demo, write_json_atomic
    from study.devices.fri.stream import rcm_error_function, stream_joint_trajectory
    from study.robot.control import ExecutionModel

    period_s = settings.period_s

    run = read_demo(run_tsv, strict=True)
    q = np.column_stack([run.column(c) for c in JOINT_COLUMNS])
    port = args.fri_port if args.fri_port is not None else proto.robot.fri_port
    print(
        f"  streaming {len(q)} joint commands every {period_s * 1000:g} ms "
        f"to the robot (FRI, this PC on UDP {port}) ..."
    )
    result = stream_joint_trajectory(
        q,
        period_s,
        port,
        rcm_error_mm=rcm_error_function(proto.rcm.point_mm, proto.tool.shaft_length_mm / 1000.0),
        max_rcm_error_mm=proto.rcm.max_error_mm,
        fifo=args.fifo,
        krc_address=proto.robot.krc_address,
        krl=proto.robot.krl,
    )
    record = {
        "format_version": 1,
        "run": run_tsv.name,
        "target": "fri",
        "completed": result.completed,
        "stop_reason": result.stop_reason,
        "n_commanded": result.n_commanded,
        "max_measured_rcm_error_mm": result.max_rcm_error_mm,
        "q_measured_end_rad": result.q_measured_rad[-1] if len(result.q_measured_rad) else None,
        "krc_stat": result.krc_stat,
        "controller": settings.to_json(),
        "execution_model": ExecutionModel.over_fri(period_s, port, proto.robot.krc_address).to_json(),
    }
    out = run_tsv.with_name(run_tsv.stem + "-fri.json")
    write_json_atomic(out, record)
    state = "completed" if result.completed else f"STOPPED ({result.stop_reason})"
    print(
        f"  robot: {state}; {result.n_commanded} samples commanded, "
        f"measured e_rcm max {result.max_rcm_error_mm:.3g} mm -> {out}"
    )
    return 0 if result.completed else 1


def _reproduce_shared(args: argparse.Namespace, proto) -> int:
    """``--shared-control``: the phase-based follower with the scripted operator inputs, on sim or over FRI."""
    from study.errors import StudyError
    from study.learning import GaussianTrajectory
    from study.robot import LWR4, OperatorEvent, SharedControl, reproduce_shared
    from study.robot.runfile import next_run_number, write_run
    from study.sim.scene import SceneGeometry, check_run
    from study.sim.scene_reproduce import settings_from_protocol

    if args.gmr is None:
        raise StudyError(
            "--shared-control needs --gmr (a gmr.tsv with the learned covariance: the adaptation conditions on it)"
        )
    gmr = args.gmr.resolve()
    trajectory = GaussianTrajectory.from_tsv(gmr)
    participant = gmr.parent.parent.name
    learned_from = gmr.parent.name
    out = args.out or gmr.parent.parent / "M3"
    k = args.run or next_run_number(out)
    try:
        settings = settings_from_protocol(proto, secondary=args.secondary)
    except ValueError as exc:
        raise StudyError(f"controller settings: {exc}") from None
    events = [
        OperatorEvent(max(0.0, phase - args.via_lead), "via_point", t_s=phase, point_mm=xyz, sd_mm=sd)
        for phase, xyz, sd in args.via_point
    ]
    events += [OperatorEvent(t, "hold") for t in args.hold_at] + [OperatorEvent(t, "resume") for t in args.resume_at]
    robot = LWR4(proto.tool.shaft_length_mm / 1000.0)
    q0 = np.radians(proto.robot.home_deg)
    shared_meta = {"condition": "M3", "gmr": f"{participant}/{learned_from}/{gmr.name}"}
    meta = {"participant_id": participant, "learned_from": learned_from, "source": shared_meta["gmr"]}
    path = out / f"run-{k}.tsv"
    if args.robot == "sim":
        run = reproduce_shared(
            trajectory, proto.rcm.point_mm, q0, robot=robot, settings=settings, events=events, shared_meta=shared_meta
        )
        check = check_run(run, SceneGeometry.from_protocol(proto)).summary()
        write_run(run, path, {**meta, "replay_check": check}, decimate=args.record_every)
        where = "simulation"
        completed, stopped, e_rcm = run.completed, run.stopped_reason, run.e_rcm_max_mm
        records = run.via_points
    else:
        from study.devices.fri.shared import run_shared_over_fri

        control = SharedControl(trajectory, proto.rcm.point_mm, q0, robot=robot, settings=settings)
        port = args.fri_port if args.fri_port is not None else proto.robot.fri_port
        print(f"shared control over FRI (joint impedance, this PC on UDP {port}) ...")
        summary = run_shared_over_fri(
            control,
            port,
            events=events,
            max_rcm_error_mm=proto.rcm.max_error_mm,
            fifo=args.fifo,
            krc_address=proto.robot.krc_address,
            krl=proto.robot.krl,
            shared_meta=shared_meta,
        )
        run = summary.to_run(control)
        check = check_run(run, SceneGeometry.from_protocol(proto)).summary()  # what the arm did, checked after
        write_run(run, path, {**meta, **summary.run_meta(), "replay_check": check}, decimate=args.record_every)
        where = "robot over FRI"
        completed, stopped, e_rcm = summary.completed, summary.stop_reason, summary.max_rcm_error_mm
        records = control.via_points
    for v in records:
        state = "accepted" if v.accepted else f"REFUSED: {v.reason}"
        print(f"  via-point {v.seq} at phase {v.t_s:g} s (asked at {v.added_at_s:.3f} s): {state}")
    for h in run.holds:
        print(f"  {h['action']} at {h['at_s']:.3f} s (phase {h['phase_s']:.3f} s)")
    print(
        f"shared-control run ({where}) -> {path}: {len(run.t_s)} steps, e_tra max {run.e_tra_max_mm:.3g} mm, "
        f"e_rcm max {e_rcm:.3g} mm" + ("" if completed else f"; STOPPED: {stopped}")
    )
    print(
        f"  replay check ({check['n_checked']} samples): {'ok' if check['ok'] else 'PROBLEMS'}; "
        f"self-collision {'yes' if check['self_collision'] else 'no'}, "
        f"phantom {'yes' if check['phantom_collision'] else 'no'}, wall {'yes' if check['wall_collision'] else 'no'}"
    )
    for line in check["joint_limit_violations"] + check["velocity_limit_violations"] + check["contacts"]:
        print(f"    {line}")
    return 0 if completed and check["ok"] else 1


def _urdf(args: argparse.Namespace) -> int:
    from study.robot.urdf import write_urdf

    length_mm = (
        args.tool_length_mm if args.tool_length_mm is not None else load_protocol(args.protocol).tool.shaft_length_mm
    )
    path = write_urdf(args.out, length_mm / 1000.0)
    print(f"wrote {path} (KUKA LWR 4+ with a {length_mm:g} mm shaft; generated from study.robot.kinematics)")
    return 0
