"""Study protocol files (TOML) turned into frozen, typed objects.

A protocol describes one study: its modalities and repetitions, the reference contour on the phantom,
the RCM point, tool geometry, the devices and their settings, and calibration acceptance thresholds.
``protocols/tumor_resection.toml`` is the paper's study.  Every malformed file raises
:class:`~study.errors.ProtocolError` naming the file, the key and what was expected.
"""

from __future__ import annotations

import builtins
import ipaddress
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import make_interp_spline

from study.errors import ProtocolError

__all__ = [
    "PROTOCOL_FORMAT_VERSION",
    "CalibrationSettings",
    "Contour",
    "HeadsetSettings",
    "KrlHandshake",
    "Modality",
    "ProbeGeometry",
    "Protocol",
    "RcmSettings",
    "RobotSettings",
    "SharedControlCondition",
    "ToolGeometry",
    "TrackerSettings",
    "default_protocol_path",
    "load_protocol",
    "with_shared_control",
]

PROTOCOL_FORMAT_VERSION = 1
TRACKER_TYPES = ("polaris_vicra", "polaris_vega")
COUNTERBALANCING = ("latin_square", "fixed")
TLX_VARIANTS = ("raw", "weighted")
DEVICES = ("robot", "tracker", "headset")


def default_protocol_path() -> Path:
    """The paper's protocol shipped with the platform (``protocols/tumor_resection.toml``)."""
    return Path(__file__).resolve().parent.parent / "protocols" / "tumor_resection.toml"


@dataclass(frozen=True)
class Modality:
    """One demonstration modality (the paper's M1 or M2)."""

    id: str
    name: str
    description: str
    devices: tuple[str, ...]
    repetitions: int


@dataclass(frozen=True)
class SharedControlCondition:
    """The optional shared-control condition (issue #20): reproduction adjusted online by the operator.

    After the reproduction steps, the robot reproduces the trajectory learned from ``learned_from``
    ``repetitions`` times while the operator may add via-points, hold and undo
    (:mod:`study.robot.shared`); then the NASA-TLX of the condition.  Its files live in
    ``sub-<id>/<id>/`` like a modality's.

    Attributes
    ----------
    id : str
        The condition id, also its folder (default ``"M3"``); distinct from every modality id.
    name : str
    learned_from : str
        The modality whose ``gmr.tsv`` is adapted.
    repetitions : int
        Adapted runs per participant.
    via_point_sd_mm : float
        The tolerance (standard deviation, mm) of an operator via-point.
    tlx : bool
        Whether a NASA-TLX follows the runs.
    correction_threshold_mm : float
        The simulated operator corrects where the trajectory passes farther than this from the contour.
    """

    id: str = "M3"
    name: str = "shared_control"
    learned_from: str = "M2"
    repetitions: int = 3
    via_point_sd_mm: float = 1.0
    tlx: bool = True
    correction_threshold_mm: float = 1.5

    def as_modality(self) -> Modality:
        """The condition as a :class:`Modality` record, for what treats it like one (its NASA-TLX)."""
        return Modality(
            id=self.id,
            name=self.name,
            description=f"reproduction of the trajectory learned from {self.learned_from}, adjusted by the operator",
            devices=("robot",),
            repetitions=self.repetitions,
        )


@dataclass(frozen=True, eq=False)
class Contour:
    """The reference trajectory on the phantom, in the robot base frame {B} (mm).

    An open cubic spline through ``points_mm`` (chord-length parameterised), from the start dot
    (first point) to the end dot (last point).
    """

    points_mm: np.ndarray  # (n, 3)

    def sample(self, n: int = 500) -> np.ndarray:
        """``n`` points evenly spaced in arc length along the contour, shape (n, 3), mm."""
        dense = self._spline_points(max(20 * len(self.points_mm), 4 * n))
        seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        targets = np.linspace(0.0, s[-1], n)
        return np.column_stack([np.interp(targets, s, dense[:, k]) for k in range(3)])

    def length_mm(self) -> float:
        """Arc length of the contour (mm)."""
        dense = self._spline_points(4000)
        return float(np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1)))

    def _spline_points(self, n: int) -> np.ndarray:
        chord = np.linalg.norm(np.diff(self.points_mm, axis=0), axis=1)
        u = np.concatenate([[0.0], np.cumsum(chord)])
        k = min(3, len(self.points_mm) - 1)
        spline = make_interp_spline(u, self.points_mm, k=k)
        return spline(np.linspace(0.0, u[-1], n))


@dataclass(frozen=True, eq=False)
class RcmSettings:
    point_mm: np.ndarray  # (3,) in {B}
    max_error_mm: float
    insertion_depth_mm: tuple[float, float]


@dataclass(frozen=True)
class ToolGeometry:
    shaft_length_mm: float
    shaft_diameter_mm: float


@dataclass(frozen=True)
class ProbeGeometry:
    shaft_length_mm: float
    max_shaft_rcm_distance_mm: float


KRL_QUALITIES = ("BAD", "OK", "PERFECT")  # FRI_QUALITY names at which commanding is allowed (friComm.h)


@dataclass(frozen=True)
class KrlHandshake:
    """The KRL program's side of the FRI monitor -> command handshake (``[robot.krl]``, docs/fri.md).

    The remote writes its request into ``$FRI_FRM_INT[request_index]`` and the control scheme it wants
    into ``$FRI_FRM_INT[scheme_index]``; the KRL program answers with its state in
    ``$FRI_TO_INT[state_index]``.  Indices are KRL's (1-based).  The defaults are the Stanford
    FRILibrary's ``FRIControl.src``; a lab whose KRL program uses other variables or values sets them
    here, and the virtual KRC plays that program instead.

    Attributes
    ----------
    request_index, scheme_index, state_index : int
        1--16.
    request_start : int
        The request on which the program calls ``friStart`` (MON -> CMD), once the quality is at least
        ``min_quality``.
    request_stop : int
        ``friStop`` (CMD -> MON).
    request_close : tuple of int
        Requests that end the program's loop: ``friClose`` after a few last packets.
    state_mon, state_cmd, state_closed : int
        What the program writes while in MON, in CMD, and once closing.
    scheme_joint_position, scheme_cartesian_impedance, scheme_joint_impedance : int
        The scheme values the program maps to FRI_CTRL POSITION, CART_IMP and JNT_IMP.
    min_quality : str
        The FRI quality the program needs for ``friStart``; in CMD it returns to MON whenever the
        quality falls below it (BAD, OK or PERFECT).
    """

    request_index: int = 16
    scheme_index: int = 15
    state_index: int = 16
    request_start: int = 10
    request_stop: int = 20
    request_close: tuple[int, ...] = (30, 40)
    state_mon: int = 10
    state_cmd: int = 20
    state_closed: int = 30
    scheme_joint_position: int = 10
    scheme_cartesian_impedance: int = 20
    scheme_joint_impedance: int = 30
    min_quality: str = "OK"


@dataclass(frozen=True, eq=False)
class RobotSettings:
    model: str
    home_deg: np.ndarray  # (7,)
    fri_port: int
    fri_cycle_ms: float
    control_period_ms: float
    krl: KrlHandshake = KrlHandshake()
    krc_address: str = ""  # the KRC's IPv4 address; "" = the first KRC that sends (docs/fri.md)


@dataclass(frozen=True)
class TrackerSettings:
    type: str
    rate_hz: float
    noise_rms_mm: float
    serial_port: str
    host: str
    port: int
    probe_rom: Path
    reference_rom: Path


@dataclass(frozen=True)
class HeadsetSettings:
    """``[headset]``: the OpenIGTLink stream (``docs/ar-stream.md``).

    ``header_version`` and ``client_stall_timeout_s`` may be left out (1 and 2.0 s).
    """

    igtl_port: int
    bind_address: str
    units: str
    header_version: int = 1
    client_stall_timeout_s: float = 2.0


@dataclass(frozen=True)
class CalibrationSettings:
    pivot_poses: int
    hand_eye_poses: int
    validation_positions: int
    workspace_mm: tuple[float, float, float]
    headset_points: int
    accept_pivot_rms_mm: float
    accept_hand_eye_median_mm: float
    accept_headset_fre_mm: float


@dataclass(frozen=True, eq=False)
class Protocol:
    """A whole study protocol; build it with :func:`load_protocol`."""

    path: Path
    format_version: int
    name: str
    task: str
    participants_planned: int
    counterbalancing: str
    tlx: str
    modalities: tuple[Modality, ...]
    contour: Contour
    rcm: RcmSettings
    tool: ToolGeometry
    probe: ProbeGeometry
    robot: RobotSettings
    tracker: TrackerSettings
    headset: HeadsetSettings
    calibration: CalibrationSettings
    #: the shared-control condition, None when the protocol has none or it is disabled
    shared_control: SharedControlCondition | None = None

    def modality(self, modality_id: str) -> Modality:
        for m in self.modalities:
            if m.id == modality_id:
                return m
        known = ", ".join(m.id for m in self.modalities)
        raise ProtocolError(f"{self.path}: no modality {modality_id!r} (the protocol has {known})")

    @property
    def modality_ids(self) -> tuple[str, ...]:
        return tuple(m.id for m in self.modalities)

    def missing_files(self) -> list[str]:
        """Files the protocol names that do not exist (ROM files), as messages."""
        out = []
        roms = (("tracker.probe_rom", self.tracker.probe_rom), ("tracker.reference_rom", self.tracker.reference_rom))
        for key, p in roms:
            if not p.is_file():
                out.append(f"{self.path}: key '{key}': file {p} does not exist")
        return out


class _Table:
    """A TOML table with the file and key path, so that every error names both."""

    def __init__(self, path: Path, data: dict[str, Any], prefix: str = "") -> None:
        self.path = path
        self.data = data
        self.prefix = prefix

    def _key(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def fail(self, key: str, expected: str, got: Any = None, *, missing: bool = False) -> ProtocolError:
        if missing:
            return ProtocolError(f"{self.path}: key '{self._key(key)}' is missing: expected {expected}")
        return ProtocolError(f"{self.path}: key '{self._key(key)}': expected {expected}, got {got!r}")

    def get(self, key: str, expected: str) -> Any:
        if key not in self.data:
            raise self.fail(key, expected, missing=True)
        return self.data[key]

    def table(self, key: str) -> _Table:
        value = self.get(key, "a table")
        if not isinstance(value, dict):
            raise self.fail(key, "a table", value)
        return _Table(self.path, value, f"{self._key(key)}.")

    def tables(self, key: str) -> list[_Table]:
        value = self.get(key, "an array of tables ([[...]])")
        if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
            raise self.fail(key, "a non-empty array of tables ([[...]])", value)
        return [_Table(self.path, v, f"{self._key(key)}[{i}].") for i, v in enumerate(value)]

    def str(self, key: str, choices: tuple[str, ...] | None = None, *, allow_empty: bool = False) -> str:
        if choices:
            expected = f"one of {', '.join(choices)}"
        else:
            expected = "a string" if allow_empty else "a non-empty string"
        value = self.get(key, expected)
        bad_choice = choices is not None and value not in choices
        if not isinstance(value, str) or bad_choice or (not allow_empty and not value.strip()):
            raise self.fail(key, expected, value)
        return value

    def int(self, key: builtins.str, *, minimum: builtins.int = 1, maximum: builtins.int | None = None) -> builtins.int:
        expected = f"an integer >= {minimum}" + (f" and <= {maximum}" if maximum is not None else "")
        value = self.get(key, expected)
        if (
            isinstance(value, bool)
            or not isinstance(value, int)
            or value < minimum
            or (maximum is not None and value > maximum)
        ):
            raise self.fail(key, expected, value)
        return value

    def float(self, key: builtins.str, *, positive: bool = True) -> builtins.float:
        expected = "a positive number" if positive else "a number"
        value = self.get(key, expected)
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not np.isfinite(value)
            or (positive and value <= 0)
        ):
            raise self.fail(key, expected, value)
        return float(value)

    def vector(self, key: builtins.str, length: builtins.int) -> np.ndarray:
        expected = f"a list of {length} numbers"
        value = self.get(key, expected)
        if (
            not isinstance(value, list)
            or len(value) != length
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
            or not np.all(np.isfinite(value))
        ):
            raise self.fail(key, expected, value)
        return np.array(value, dtype=float)

    def points(self, key: builtins.str, *, min_points: builtins.int) -> np.ndarray:
        expected = f"a list of at least {min_points} [x, y, z] points"
        value = self.get(key, expected)
        if not isinstance(value, list) or len(value) < min_points:
            raise self.fail(key, expected, value)
        rows = []
        for i, row in enumerate(value):
            if (
                not isinstance(row, list)
                or len(row) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in row)
                or not np.all(np.isfinite(row))
            ):
                raise self.fail(f"{key}[{i}]", "an [x, y, z] point of 3 numbers", row)
            rows.append(row)
        return np.array(rows, dtype=float)

    def str_list(self, key: builtins.str, choices: tuple[builtins.str, ...]) -> tuple[builtins.str, ...]:
        expected = f"a non-empty list drawn from {', '.join(choices)}"
        value = self.get(key, expected)
        if not isinstance(value, list) or not value or not all(isinstance(v, str) and v in choices for v in value):
            raise self.fail(key, expected, value)
        return tuple(value)

    def bool(self, key: builtins.str) -> builtins.bool:
        value = self.get(key, "true or false")
        if not isinstance(value, bool):
            raise self.fail(key, "true or false", value)
        return value


_SHARED_CONTROL_KEYS = frozenset(
    {"enabled", "id", "name", "learned_from", "repetitions", "via_point_sd_mm", "tlx", "correction_threshold_mm"}
)


def _shared_control(
    top: _Table, modality_ids: tuple[str, ...], *, force: bool = False
) -> SharedControlCondition | None:
    """The ``[shared_control]`` table; None if absent or ``enabled = false`` (unless ``force``)."""
    if "shared_control" not in top.data:
        return SharedControlCondition() if force else None
    t = top.table("shared_control")
    unknown = sorted(set(t.data) - _SHARED_CONTROL_KEYS)
    if unknown:
        raise t.fail(unknown[0], f"one of the keys {', '.join(sorted(_SHARED_CONTROL_KEYS))}", t.data[unknown[0]])
    enabled = t.bool("enabled")
    default = SharedControlCondition()
    cond = SharedControlCondition(
        id=t.str("id") if "id" in t.data else default.id,
        name=t.str("name") if "name" in t.data else default.name,
        learned_from=t.str("learned_from", modality_ids) if "learned_from" in t.data else default.learned_from,
        repetitions=t.int("repetitions", minimum=1, maximum=100) if "repetitions" in t.data else default.repetitions,
        via_point_sd_mm=t.float("via_point_sd_mm") if "via_point_sd_mm" in t.data else default.via_point_sd_mm,
        tlx=t.bool("tlx") if "tlx" in t.data else default.tlx,
        correction_threshold_mm=(
            t.float("correction_threshold_mm")
            if "correction_threshold_mm" in t.data
            else default.correction_threshold_mm
        ),
    )
    if cond.id in modality_ids:
        raise t.fail("id", f"a condition id distinct from the modality ids ({', '.join(modality_ids)})", cond.id)
    if cond.learned_from not in modality_ids:
        raise t.fail("learned_from", f"one of {', '.join(modality_ids)}", cond.learned_from)
    return cond if (enabled or force) else None


def with_shared_control(protocol: Protocol, **overrides: Any) -> Protocol:
    """A copy of ``protocol`` with the shared-control condition enabled (``study demo --shared-control``).

    The condition's settings come from the protocol file's ``[shared_control]`` table (whatever its
    ``enabled``), else the defaults of :class:`SharedControlCondition`; ``overrides`` replace fields
    (``repetitions=1``, ...).

    Raises
    ------
    ProtocolError
        If the table is malformed, or an override is not a field or clashes with a modality id.
    """
    cond = protocol.shared_control
    if cond is None:
        try:
            raw = tomllib.loads(protocol.path.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError):
            raw = {}
        cond = _shared_control(_Table(protocol.path, raw), protocol.modality_ids, force=True)
    assert cond is not None
    fields = set(SharedControlCondition.__dataclass_fields__)
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ProtocolError(f"shared_control has no setting {bad[0]!r} (settings: {', '.join(sorted(fields))})")
    cond = replace(cond, **overrides)
    if cond.id in protocol.modality_ids or cond.learned_from not in protocol.modality_ids:
        raise ProtocolError(
            f"{protocol.path}: shared_control: id {cond.id!r} must differ from the modality ids and "
            f"learned_from {cond.learned_from!r} must be one of them ({', '.join(protocol.modality_ids)})"
        )
    return replace(protocol, shared_control=cond)


#: consecutive contour points closer than this (mm) are the same point: a zero-length spline segment
CONTOUR_MIN_SEGMENT_MM = 1e-3


def _distinct_neighbours(table: _Table, points: np.ndarray) -> np.ndarray:
    """Refuse consecutive equal points: the chord-length spline would get a zero-length segment."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    short = np.flatnonzero(seg < CONTOUR_MIN_SEGMENT_MM)
    if len(short):
        i = int(short[0])
        more = f" (and {len(short) - 1} more such pair(s))" if len(short) > 1 else ""
        key = table._key("points_mm")
        raise ProtocolError(
            f"{table.path}: key '{key}': {key}[{i}] and [{i + 1}] are the same point "
            f"{points[i].tolist()} (closer than {CONTOUR_MIN_SEGMENT_MM:g} mm){more}: a zero-length segment of "
            "the contour's spline; remove the repeated point"
        )
    return points


_KRL_INDEX_KEYS = ("request_index", "scheme_index", "state_index")
_KRL_CODE_KEYS = (
    "request_start",
    "request_stop",
    "state_mon",
    "state_cmd",
    "state_closed",
    "scheme_joint_position",
    "scheme_cartesian_impedance",
    "scheme_joint_impedance",
)
_KRL_INT32_MAX = 2**31 - 1


def _krl_handshake(robot_t: _Table) -> KrlHandshake:
    """``[robot.krl]``: optional, every key optional (the default is Stanford's ``FRIControl.src``)."""
    if "krl" not in robot_t.data:
        return KrlHandshake()
    krl_t = robot_t.table("krl")
    known = (*_KRL_INDEX_KEYS, *_KRL_CODE_KEYS, "request_close", "min_quality")
    for key in krl_t.data:
        if key not in known:
            raise krl_t.fail(key, f"one of the handshake settings {', '.join(known)}", key)
    values: dict[str, Any] = {}
    for key in _KRL_INDEX_KEYS:
        if key in krl_t.data:
            values[key] = krl_t.int(key, minimum=1, maximum=16)
    for key in _KRL_CODE_KEYS:
        if key in krl_t.data:
            values[key] = krl_t.int(key, minimum=1, maximum=_KRL_INT32_MAX)
    if "request_close" in krl_t.data:
        close = krl_t.get("request_close", "a non-empty list of positive integers")
        if (
            not isinstance(close, list)
            or not close
            or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= _KRL_INT32_MAX for v in close)
        ):
            raise krl_t.fail("request_close", "a non-empty list of positive integers", close)
        values["request_close"] = tuple(close)
    if "min_quality" in krl_t.data:
        values["min_quality"] = krl_t.str("min_quality", KRL_QUALITIES)
    krl = KrlHandshake(**values)
    if krl.request_index == krl.scheme_index:
        raise krl_t.fail(
            "scheme_index",
            f"an index other than request_index ({krl.request_index}): both are $FRI_FRM_INT",
            krl.scheme_index,
        )
    groups = (
        [("request_start", krl.request_start), ("request_stop", krl.request_stop)]
        + [("request_close", v) for v in krl.request_close],
        [("state_mon", krl.state_mon), ("state_cmd", krl.state_cmd), ("state_closed", krl.state_closed)],
        [
            ("scheme_joint_position", krl.scheme_joint_position),
            ("scheme_cartesian_impedance", krl.scheme_cartesian_impedance),
            ("scheme_joint_impedance", krl.scheme_joint_impedance),
        ],
    )
    for group in groups:
        seen: dict[int, str] = {}
        for key, value in group:
            if value in seen:
                other = "another request_close value" if seen[value] == key else seen[value]
                raise krl_t.fail(key, f"a value other than {other}'s: the KRL program could not tell them apart", value)
            seen[value] = key
    return krl


def _krc_address(robot_t: _Table) -> str:
    """``robot.krc_address`` (optional): "" or an IPv4 address."""
    if "krc_address" not in robot_t.data:
        return ""
    value = robot_t.str("krc_address", allow_empty=True).strip()
    try:
        return str(ipaddress.IPv4Address(value)) if value else ""
    except ValueError:
        raise robot_t.fail("krc_address", 'the KRC\'s IPv4 address (e.g. "192.168.0.20") or ""', value) from None


def load_protocol(path: str | Path | None = None) -> Protocol:
    """Read and validate a protocol file.

    Parameters
    ----------
    path : path-like, optional
        The TOML file; default :func:`default_protocol_path`.

    Raises
    ------
    ProtocolError
        If the file is missing, is not valid TOML, or any key is missing or of the wrong kind.
    """
    path = Path(path) if path is not None else default_protocol_path()
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProtocolError(f"{path}: protocol file not found; pass the path of a .toml protocol file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ProtocolError(f"{path}: cannot read the protocol file: {exc}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{path}: not valid TOML: {exc}") from None

    top = _Table(path, raw)
    version = top.int("format_version", minimum=1)
    if version != PROTOCOL_FORMAT_VERSION:
        raise top.fail("format_version", f"{PROTOCOL_FORMAT_VERSION} (the version this platform reads)", version)

    study = top.table("study")
    modalities = []
    for t in top.tables("modalities"):
        modalities.append(
            Modality(
                id=t.str("id"),
                name=t.str("name"),
                description=t.str("description", allow_empty=True),
                devices=t.str_list("devices", DEVICES),
                repetitions=t.int("repetitions", minimum=1, maximum=100),
            )
        )
    ids = [m.id for m in modalities]
    if len(set(ids)) != len(ids):
        raise top.fail("modalities", "modality ids that are unique", ids)

    contour_t = top.table("contour")
    contour_t.str("kind", ("points",))
    contour = Contour(points_mm=_distinct_neighbours(contour_t, contour_t.points("points_mm", min_points=2)))

    rcm_t = top.table("rcm")
    depth = rcm_t.vector("insertion_depth_mm", 2)
    if not 0.0 <= depth[0] < depth[1]:
        raise rcm_t.fail("insertion_depth_mm", "[min, max] with 0 <= min < max", depth.tolist())
    rcm = RcmSettings(
        point_mm=rcm_t.vector("point_mm", 3),
        max_error_mm=rcm_t.float("max_error_mm"),
        insertion_depth_mm=(float(depth[0]), float(depth[1])),
    )

    tool_t = top.table("tool")
    tool = ToolGeometry(tool_t.float("shaft_length_mm"), tool_t.float("shaft_diameter_mm"))
    probe_t = top.table("probe")
    probe = ProbeGeometry(probe_t.float("shaft_length_mm"), probe_t.float("max_shaft_rcm_distance_mm"))

    robot_t = top.table("robot")
    cycle = robot_t.float("fri_cycle_ms")
    if not 1.0 <= cycle <= 100.0:
        raise robot_t.fail("fri_cycle_ms", "a cycle between 1 and 100 ms (KRL friOpen)", cycle)
    robot = RobotSettings(
        model=robot_t.str("model", ("kuka_lwr4plus",)),
        home_deg=robot_t.vector("home_deg", 7),
        fri_port=robot_t.int("fri_port", minimum=1, maximum=65535),
        fri_cycle_ms=cycle,
        control_period_ms=robot_t.float("control_period_ms"),
        krl=_krl_handshake(robot_t),
        krc_address=_krc_address(robot_t),
    )

    tracker_t = top.table("tracker")
    base = path.parent
    tracker = TrackerSettings(
        type=tracker_t.str("type", TRACKER_TYPES),
        rate_hz=tracker_t.float("rate_hz"),
        noise_rms_mm=tracker_t.float("noise_rms_mm", positive=False),
        serial_port=tracker_t.str("serial_port", allow_empty=True),
        host=tracker_t.str("host"),
        port=tracker_t.int("port", minimum=1, maximum=65535),
        probe_rom=base / tracker_t.str("probe_rom"),
        reference_rom=base / tracker_t.str("reference_rom"),
    )

    headset_t = top.table("headset")
    headset = HeadsetSettings(
        igtl_port=headset_t.int("igtl_port", minimum=1, maximum=65535),
        bind_address=headset_t.str("bind_address"),
        units=headset_t.str("units", ("m", "mm")),
        header_version=headset_t.int("header_version", minimum=1, maximum=2)
        if "header_version" in headset_t.data
        else 1,
        client_stall_timeout_s=(
            headset_t.float("client_stall_timeout_s") if "client_stall_timeout_s" in headset_t.data else 2.0
        ),
    )

    cal_t = top.table("calibration")
    ws = cal_t.vector("workspace_mm", 3)
    if np.any(ws <= 0):
        raise cal_t.fail("workspace_mm", "three positive extents", ws.tolist())
    calibration = CalibrationSettings(
        pivot_poses=cal_t.int("pivot_poses", minimum=4),
        hand_eye_poses=cal_t.int("hand_eye_poses", minimum=3),
        validation_positions=cal_t.int("validation_positions", minimum=1),
        workspace_mm=(float(ws[0]), float(ws[1]), float(ws[2])),
        headset_points=cal_t.int("headset_points", minimum=3),
        accept_pivot_rms_mm=cal_t.float("accept_pivot_rms_mm"),
        accept_hand_eye_median_mm=cal_t.float("accept_hand_eye_median_mm"),
        accept_headset_fre_mm=cal_t.float("accept_headset_fre_mm"),
    )

    return Protocol(
        path=path,
        format_version=version,
        name=study.str("name"),
        task=study.str("task"),
        participants_planned=study.int("participants_planned", minimum=1),
        counterbalancing=study.str("counterbalancing", COUNTERBALANCING),
        tlx=study.str("tlx", TLX_VARIANTS),
        modalities=tuple(modalities),
        contour=contour,
        rcm=rcm,
        tool=tool,
        probe=probe,
        robot=robot,
        tracker=tracker,
        headset=headset,
        calibration=calibration,
        shared_control=_shared_control(top, tuple(ids)),
    )
