"""Wire messages of the middle-level interface (MLI): pydantic models, one per message.

Four kinds, each a discriminated union (see ``docs/protocol.md`` for examples):

- :data:`Request`: what an application (or the planner, towards a controller) sends, keyed on
  ``"op"``.  The MCI operations keep the names and argument names of OpenRTM
  ``JARA_ARM::ManipulatorCommonInterface_Common`` / ``_Middle`` (rev. 20140120); ``hello``,
  ``taskBegin``, ``taskEnd`` and ``dwell`` are cospace extensions.
- :class:`Reply`: the answer to one request (``re`` = the request's ``id``), with MCI's result
  code and, by their IDL names, the operation's out parameters.
- :data:`Event`: pushed unasked to applications and observers, keyed on ``"event"``.
- :data:`Report`: what a controller pushes up (feedback, done, failed, fault), keyed on
  ``"op"``.

Units are SI as in MCI: metres, radians, seconds; poses are the tool frame T in the workspace
frame W (``X_WT``), a 3x4 homogeneous matrix ``[R | p]`` row by row.  Every model is frozen,
rejects unknown fields, and rejects NaN and infinite numbers.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    model_validator,
)

from cospace.protocol.codes import ReturnId, code_name
from cospace.protocol.element_ranges import RANGES_PATTERN
from cospace.protocol.limits import (
    MAX_DWELL_S,
    MAX_ID,
    MAX_ITEMS,
    MAX_JOINTS,
    MAX_LABEL,
    MAX_LINE,
    MAX_NAME,
    MAX_SAFE_INT,
    MAX_TEXT,
    PROTOCOL_VERSION,
    ROTATION_TOL,
)

# ---------------------------------------------------------------------------------------------
# Scalar types


Float = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite JSON number (ints accepted, booleans and strings not)."""
Seconds = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0)]
"""A finite, non-negative duration or time in s."""
SafeInt = Annotated[int, Field(strict=True, ge=-MAX_SAFE_INT, le=MAX_SAFE_INT)]
ULong = Annotated[int, Field(strict=True, ge=0, le=2**32 - 1)]
"""IDL ``unsigned long``."""
Percent = Annotated[int, Field(strict=True, ge=0, le=100)]
"""A ratio in % (MCI ``spdRatio``, ``angleRatio``)."""
Seq = Annotated[int, Field(strict=True, ge=0, le=MAX_SAFE_INT)]
"""A sequence number."""
_PRINTABLE = r"^[^\x00-\x1f\x7f]+$"
RequestId = (
    Annotated[int, Field(strict=True, ge=-MAX_SAFE_INT, le=MAX_SAFE_INT)]
    | Annotated[
        str, StringConstraints(strict=True, min_length=1, max_length=MAX_ID, pattern=_PRINTABLE)
    ]
)
"""A request id chosen by the sender: an integer (|id| < 2**53) or a printable string."""
Name = Annotated[
    str,
    StringConstraints(
        strict=True, min_length=1, max_length=MAX_NAME, pattern=r"^[A-Za-z0-9_.:-]+$"
    ),
]
"""An arm name as in the cell file."""
Label = Annotated[
    str, StringConstraints(strict=True, min_length=1, max_length=MAX_LABEL, pattern=_PRINTABLE)
]
"""A task name or label."""
Text = Annotated[str, StringConstraints(strict=True, max_length=MAX_TEXT)]
"""Free text (reasons, descriptions)."""
Bool = Annotated[bool, Field(strict=True)]

Role = Literal["application", "controller", "observer"]
ArmStateName = Literal["IDLE", "BUSY", "WAIT"]
Origin = Literal["app", "wp", "step_aside", "return"]


def _check_rigid(m: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    """Reject a 3x4 matrix whose rotation part is not a proper rotation (orthonormal, det +1)."""
    R = np.array([row[:3] for row in m], dtype=np.float64)
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ROTATION_TOL:
        raise ValueError(
            f"rotation part (first 3 columns) is not orthonormal: max |R^T R - I| = {err:.3g} "
            f"> {ROTATION_TOL:g}"
        )
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > ROTATION_TOL:
        raise ValueError(f"rotation part is a reflection (det = {det:.3g}), not a rotation")
    return m


Row4 = tuple[Float, Float, Float, Float]
HgMatrix = Annotated[tuple[Row4, Row4, Row4], AfterValidator(_check_rigid)]
"""MCI ``HgMatrix``: 3x4 homogeneous matrix ``[R | p]`` row by row; ``p`` in m, ``R`` a rotation."""
JointPos = Annotated[tuple[Float, ...], Field(min_length=1, max_length=MAX_JOINTS)]
"""MCI ``JointPos``: joint angles in rad (prismatic joints in m), one per axis."""
DoubleSeq = Annotated[tuple[Float, ...], Field(min_length=1, max_length=MAX_JOINTS)]
"""MCI ``DoubleSeq``: one value per axis (units per operation)."""


class FieldValueError(ValueError):
    """A model validator's error that belongs to one field, so the error reply can name it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _require_v(schema: dict[str, Any]) -> None:
    """JSON Schema hook: ``v`` has a Python default but is required on the wire."""
    required = schema.setdefault("required", [])
    if "v" not in required:
        required.insert(0, "v")


class WireModel(BaseModel):
    """Base of every wire model: frozen, unknown fields rejected, finite numbers only."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Message(WireModel):
    """Base of every top-level message: carries the protocol version ``v``."""

    model_config = ConfigDict(json_schema_extra=_require_v)

    v: Literal[1] = PROTOCOL_VERSION
    """Protocol version (required on the wire; see
    :data:`cospace.protocol.limits.PROTOCOL_VERSION`)."""


# ---------------------------------------------------------------------------------------------
# MCI data types


class CarPosWithElbow(WireModel):
    """MCI ``CarPosWithElbow``: tool pose ``X_WT`` as a 3x4 matrix (m), elbow and structure flag.

    ``elbow`` (rad) and ``structFlag`` (arm-specific configuration bits) are carried through to
    the controller; cospace's IK ignores them and picks the solution nearest the current ``q``.
    """

    carPos: HgMatrix
    elbow: Float = 0.0
    structFlag: ULong = 0


class CartesianSpeed(WireModel):
    """MCI ``CartesianSpeed``: ``translation`` in m/s, ``rotation`` in rad/s."""

    translation: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0)]
    rotation: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0)]


class LimitValue(WireModel):
    """MCI ``LimitValue``: ``upper`` and ``lower`` bound (m or rad); ``lower <= upper``."""

    upper: Float
    lower: Float

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.lower > self.upper:
            raise FieldValueError("lower", f"lower ({self.lower}) > upper ({self.upper})")
        return self


class Alarm(WireModel):
    """MCI ``Alarm``: ``code``, ``type`` (FAULT / WARNING / UNKNOWN), ``description``."""

    code: ULong
    type: Literal["FAULT", "WARNING", "UNKNOWN"]
    description: Text = ""


class ManipInfo(WireModel):
    """MCI ``ManipInfo`` (field names as in the IDL, including its spelling ``manufactur``).

    ``cmdCycle`` is the controller's command cycle in ms, as MCI components report it.
    """

    manufactur: Text
    type: Text
    axisNum: ULong
    cmdCycle: ULong
    isGripper: Bool


class SessionInfo(WireModel):
    """cospace extension, the result of ``hello``: who the session is and what it may do."""

    server: Text
    """Implementation name and version, e.g. ``cospace/0.1.0``."""
    role: Role
    arm: Name | None = None
    """The arm this session owns (application, controller) or follows (observer); None: all."""
    arms: Annotated[tuple[Name, ...], Field(max_length=MAX_ITEMS)] = ()
    """Every arm of the cell."""
    maxLine: Annotated[int, Field(strict=True, ge=1)]
    """The line-size limit in bytes (newline excluded)."""
    recovered: Annotated[int, Field(strict=True, ge=0)] | None = None
    """For an application: how many ``failed`` events with ``recovered: true`` follow this
    reply at once (commands of this arm accepted by an earlier run of the daemon that ended
    before they did).  Absent when there are none."""
    authorities: Bool | None = None
    """From a controller endpoint: whether it enforces movement authorities
    (``setMovementAuthority``: rest before the limit, latched hold on expiry).  Absent or false:
    the planner never releases this arm into space another arm still holds (method
    ``guarded`` falls back to whole-path release for it)."""


PlannerState = Literal["starting", "recovering", "running", "stopping"]
"""The daemon's state: ``starting`` (reading back every arm's position after a clean start),
``recovering`` (the same after an unclean stop, e.g. the daemon was killed), ``running``,
``stopping`` (graceful shutdown).  Nothing is released while ``starting`` / ``recovering``."""


class ArmStatus(WireModel):
    """One arm as the planner sees it (``getStatus``)."""

    arm: Name
    positionKnown: Bool
    """The arm's position has been read back from its controller (standing)."""
    connected: Bool
    """The controller link is up."""
    state: ArmStateName
    queued: Annotated[int, Field(strict=True, ge=0)]
    """Commands queued, including the one in flight."""
    faults: Annotated[tuple[Name, ...], Field(max_length=MAX_ITEMS)] = ()
    """Active planner faults (``stale_feedback``, ``left_reservation``, ...)."""


class RecoveredCommand(WireModel):
    """A command accepted by an earlier run of the daemon that ended before the command did."""

    arm: Name
    cmd: RequestId
    """The id of the request that sent it (the application's wire id)."""
    op: Name
    inFlight: Bool
    """It had been released to the controller (its outcome there is unknown)."""
    reported: Bool
    """Its ``failed`` event has been sent to the arm's application (at its ``hello``)."""


class PlannerStatus(WireModel):
    """cospace extension, the result of ``getStatus``: the daemon's state for operators."""

    state: PlannerState
    reason: Text
    since: Seconds
    """Planner time (s) the state began."""
    arms: Annotated[tuple[ArmStatus, ...], Field(max_length=MAX_ITEMS)]
    recovered: Annotated[tuple[RecoveredCommand, ...], Field(max_length=MAX_ITEMS)] = ()
    """Commands of earlier runs reported (or still to be reported) as ``daemon_restarted``
    (the first :data:`~cospace.protocol.limits.MAX_ITEMS`; ``reason`` says if there are more)."""


class ErrorInfo(WireModel):
    """Why a request failed: the offending ``field`` (dotted path, None if the whole message)."""

    field: Annotated[str, StringConstraints(strict=True, max_length=MAX_TEXT)] | None = None
    reason: Text


# ---------------------------------------------------------------------------------------------
# Requests


class RequestBase(Message):
    """Base of every request: ``id`` is echoed as the reply's ``re``."""

    id: RequestId


class Hello(RequestBase):
    """cospace extension: open the session.  Must be the first request.

    ``application`` and ``controller`` sessions name the ``arm`` they serve; an ``observer``
    may name one arm to follow, or none for all.  ``credential`` is checked against the cell
    file's credentials.
    """

    op: Literal["hello"] = "hello"
    role: Role
    arm: Name | None = None
    credential: Text | None = None
    client: Text | None = None
    """Free-form client description, e.g. ``candy-app/1.2``; for logs."""

    @model_validator(mode="after")
    def _arm_needed(self) -> Self:
        if self.role != "observer" and self.arm is None:
            raise FieldValueError("arm", f"role {self.role!r} needs an arm")
        return self


class TaskBegin(RequestBase):
    """cospace extension: the commands that follow belong to task ``task`` (paper §3.4)."""

    op: Literal["taskBegin"] = "taskBegin"
    task: Label


class TaskEnd(RequestBase):
    """cospace extension: end of task ``task``; a ``taskDone`` event follows when all of its
    commands are done."""

    op: Literal["taskEnd"] = "taskEnd"
    task: Label


class Dwell(RequestBase):
    """cospace extension: stay in place for ``seconds`` (s), queued like a motion."""

    op: Literal["dwell"] = "dwell"
    seconds: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, le=MAX_DWELL_S)]


class SetMovementAuthority(RequestBase):
    """cospace extension, planner -> controller (method ``guarded``): the arm may not pass
    ``limit`` (fraction 0..1 of controller command ``cmdId``'s path, measured as the arm's path
    model measures it: tool distance for ``linear``, joint-space distance for ``joint``), the
    configuration ``qLimit`` (rad); the controller brings it to rest before that point, and
    holds it (latched until ``resume``) once ``ttl`` s pass without a renewal.  A new authority
    for the same command replaces the last (extension, renewal)."""

    op: Literal["setMovementAuthority"] = "setMovementAuthority"
    cmdId: Label
    limit: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, le=1.0)]
    qLimit: JointPos
    ttl: Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0.0, le=60.0)]


# --- ManipulatorCommonInterface_Common


class GetStatus(RequestBase):
    """cospace extension: the planner daemon's state (``status``: :class:`PlannerStatus`),
    for operators and observers; any session may ask, with or without an arm."""

    op: Literal["getStatus"] = "getStatus"


class ClearAlarms(RequestBase):
    """MCI Common ``clearAlarms()``."""

    op: Literal["clearAlarms"] = "clearAlarms"


class GetActiveAlarm(RequestBase):
    """MCI Common ``getActiveAlarm(out AlarmSeq alarms)``: reply field ``alarms``."""

    op: Literal["getActiveAlarm"] = "getActiveAlarm"


class GetFeedbackPosJoint(RequestBase):
    """MCI Common ``getFeedbackPosJoint(out JointPos pos)``: reply field ``pos`` (rad)."""

    op: Literal["getFeedbackPosJoint"] = "getFeedbackPosJoint"


class GetManipInfo(RequestBase):
    """MCI Common ``getManipInfo(out ManipInfo mInfo)``: reply field ``manipInfo``."""

    op: Literal["getManipInfo"] = "getManipInfo"


class GetSoftLimitJoint(RequestBase):
    """MCI Common ``getSoftLimitJoint(out LimitSeq softLimit)``: reply field ``softLimit`` (rad)."""

    op: Literal["getSoftLimitJoint"] = "getSoftLimitJoint"


class GetState(RequestBase):
    """MCI Common ``getState(out ULONG state)``: reply field ``state`` (bit flags, see codes)."""

    op: Literal["getState"] = "getState"


class ServoOFF(RequestBase):
    """MCI Common ``servoOFF()``."""

    op: Literal["servoOFF"] = "servoOFF"


class ServoON(RequestBase):
    """MCI Common ``servoON()``."""

    op: Literal["servoON"] = "servoON"


class SetSoftLimitJoint(RequestBase):
    """MCI Common ``setSoftLimitJoint(in LimitSeq softLimit)``: per joint, rad."""

    op: Literal["setSoftLimitJoint"] = "setSoftLimitJoint"
    softLimit: Annotated[tuple[LimitValue, ...], Field(min_length=1, max_length=MAX_JOINTS)]


# --- ManipulatorCommonInterface_Middle


class CloseGripper(RequestBase):
    """MCI Middle ``closeGripper()``."""

    op: Literal["closeGripper"] = "closeGripper"


class OpenGripper(RequestBase):
    """MCI Middle ``openGripper()``."""

    op: Literal["openGripper"] = "openGripper"


class MoveGripper(RequestBase):
    """MCI Middle ``moveGripper(in ULONG angleRatio)``: opening in % (0 closed, 100 open)."""

    op: Literal["moveGripper"] = "moveGripper"
    angleRatio: Percent


class GetBaseOffset(RequestBase):
    """MCI Middle ``getBaseOffset(out HgMatrix offset)``: reply field ``offset`` (``X_WB``, m)."""

    op: Literal["getBaseOffset"] = "getBaseOffset"


class GetFeedbackPosCartesian(RequestBase):
    """MCI Middle ``getFeedbackPosCartesian(out CarPosWithElbow pos)``: reply field ``pos``."""

    op: Literal["getFeedbackPosCartesian"] = "getFeedbackPosCartesian"


class GetMaxSpeedCartesian(RequestBase):
    """MCI Middle ``getMaxSpeedCartesian(out CartesianSpeed speed)``: reply field ``speed``."""

    op: Literal["getMaxSpeedCartesian"] = "getMaxSpeedCartesian"


class GetMaxSpeedJoint(RequestBase):
    """MCI Middle ``getMaxSpeedJoint(out DoubleSeq speed)``: reply field ``speed`` (rad/s)."""

    op: Literal["getMaxSpeedJoint"] = "getMaxSpeedJoint"


class GetMinAccelTimeCartesian(RequestBase):
    """MCI Middle ``getMinAccelTimeCartesian(out double aclTime)``: reply field ``aclTime`` (s)."""

    op: Literal["getMinAccelTimeCartesian"] = "getMinAccelTimeCartesian"


class GetMinAccelTimeJoint(RequestBase):
    """MCI Middle ``getMinAccelTimeJoint(out double aclTime)``: reply field ``aclTime`` (s)."""

    op: Literal["getMinAccelTimeJoint"] = "getMinAccelTimeJoint"


class GetSoftLimitCartesian(RequestBase):
    """MCI Middle ``getSoftLimitCartesian(out xLimit, yLimit, zLimit)``: reply fields (m)."""

    op: Literal["getSoftLimitCartesian"] = "getSoftLimitCartesian"


class MoveLinearCartesianAbs(RequestBase):
    """MCI Middle ``moveLinearCartesianAbs(in CarPosWithElbow carPoint)``: straight-line move."""

    op: Literal["moveLinearCartesianAbs"] = "moveLinearCartesianAbs"
    carPoint: CarPosWithElbow


class MoveLinearCartesianRel(RequestBase):
    """MCI Middle ``moveLinearCartesianRel(in CarPosWithElbow carPoint)``: relative to current."""

    op: Literal["moveLinearCartesianRel"] = "moveLinearCartesianRel"
    carPoint: CarPosWithElbow


class MovePTPCartesianAbs(RequestBase):
    """MCI Middle ``movePTPCartesianAbs(in CarPosWithElbow carPoint)``: PTP move to ``X_WT``."""

    op: Literal["movePTPCartesianAbs"] = "movePTPCartesianAbs"
    carPoint: CarPosWithElbow


class MovePTPCartesianRel(RequestBase):
    """MCI Middle ``movePTPCartesianRel(in CarPosWithElbow carPoint)``: PTP move by ``X_TT'``
    (the target tool frame in the current tool frame)."""

    op: Literal["movePTPCartesianRel"] = "movePTPCartesianRel"
    carPoint: CarPosWithElbow


class MovePTPJointAbs(RequestBase):
    """MCI Middle ``movePTPJointAbs(in JointPos jointPoints)``: PTP move to ``q`` (rad)."""

    op: Literal["movePTPJointAbs"] = "movePTPJointAbs"
    jointPoints: JointPos


class MovePTPJointRel(RequestBase):
    """MCI Middle ``movePTPJointRel(in JointPos jointPoints)``: PTP move by ``dq`` (rad)."""

    op: Literal["movePTPJointRel"] = "movePTPJointRel"
    jointPoints: JointPos


class MoveCircularCartesianAbs(RequestBase):
    """MCI Middle ``moveCircularCartesianAbs(carPointR, carPointT)``: arc via R to T."""

    op: Literal["moveCircularCartesianAbs"] = "moveCircularCartesianAbs"
    carPointR: CarPosWithElbow
    carPointT: CarPosWithElbow


class MoveCircularCartesianRel(RequestBase):
    """MCI Middle ``moveCircularCartesianRel(carPointR, carPointT)``: arc, relative poses."""

    op: Literal["moveCircularCartesianRel"] = "moveCircularCartesianRel"
    carPointR: CarPosWithElbow
    carPointT: CarPosWithElbow


class Pause(RequestBase):
    """MCI Middle ``pause()``: hold the current motion."""

    op: Literal["pause"] = "pause"


class Resume(RequestBase):
    """MCI Middle ``resume()``: continue a paused motion."""

    op: Literal["resume"] = "resume"


class Stop(RequestBase):
    """MCI Middle ``stop()``: stop and discard queued motions."""

    op: Literal["stop"] = "stop"


class SetAccelTimeCartesian(RequestBase):
    """MCI Middle ``setAccelTimeCartesian(in double aclTime)`` (s)."""

    op: Literal["setAccelTimeCartesian"] = "setAccelTimeCartesian"
    aclTime: Seconds


class SetAccelTimeJoint(RequestBase):
    """MCI Middle ``setAccelTimeJoint(in double aclTime)`` (s)."""

    op: Literal["setAccelTimeJoint"] = "setAccelTimeJoint"
    aclTime: Seconds


class SetBaseOffset(RequestBase):
    """MCI Middle ``setBaseOffset(in HgMatrix offset)``: base pose ``X_WB`` (m)."""

    op: Literal["setBaseOffset"] = "setBaseOffset"
    offset: HgMatrix


class SetControlPointOffset(RequestBase):
    """MCI Middle ``setControlPointOffset(in HgMatrix offset)``: tool frame in the flange (m)."""

    op: Literal["setControlPointOffset"] = "setControlPointOffset"
    offset: HgMatrix


class SetMaxSpeedCartesian(RequestBase):
    """MCI Middle ``setMaxSpeedCartesian(in CartesianSpeed speed)`` (m/s, rad/s)."""

    op: Literal["setMaxSpeedCartesian"] = "setMaxSpeedCartesian"
    speed: CartesianSpeed


class SetMaxSpeedJoint(RequestBase):
    """MCI Middle ``setMaxSpeedJoint(in DoubleSeq speed)`` (rad/s per joint)."""

    op: Literal["setMaxSpeedJoint"] = "setMaxSpeedJoint"
    speed: DoubleSeq


class SetMinAccelTimeCartesian(RequestBase):
    """MCI Middle ``setMinAccelTimeCartesian(in double aclTime)`` (s)."""

    op: Literal["setMinAccelTimeCartesian"] = "setMinAccelTimeCartesian"
    aclTime: Seconds


class SetMinAccelTimeJoint(RequestBase):
    """MCI Middle ``setMinAccelTimeJoint(in double aclTime)`` (s)."""

    op: Literal["setMinAccelTimeJoint"] = "setMinAccelTimeJoint"
    aclTime: Seconds


class SetSoftLimitCartesian(RequestBase):
    """MCI Middle ``setSoftLimitCartesian(in xLimit, yLimit, zLimit)`` (m, in W)."""

    op: Literal["setSoftLimitCartesian"] = "setSoftLimitCartesian"
    xLimit: LimitValue
    yLimit: LimitValue
    zLimit: LimitValue


class SetSpeedCartesian(RequestBase):
    """MCI Middle ``setSpeedCartesian(in ULONG spdRatio)``: % of the maximum speed."""

    op: Literal["setSpeedCartesian"] = "setSpeedCartesian"
    spdRatio: Percent


class SetSpeedJoint(RequestBase):
    """MCI Middle ``setSpeedJoint(in ULONG spdRatio)``: % of the maximum speed."""

    op: Literal["setSpeedJoint"] = "setSpeedJoint"
    spdRatio: Percent


class SetHome(RequestBase):
    """MCI Middle ``setHome(in JointPos jointPoint)`` (rad)."""

    op: Literal["setHome"] = "setHome"
    jointPoint: JointPos


class GetHome(RequestBase):
    """MCI Middle ``getHome(out JointPos jointPoint)``: reply field ``jointPoint`` (rad)."""

    op: Literal["getHome"] = "getHome"


class GoHome(RequestBase):
    """MCI Middle ``goHome()``: PTP move to the home configuration."""

    op: Literal["goHome"] = "goHome"


EXTENSION_REQUESTS: tuple[type[RequestBase], ...] = (
    Hello,
    TaskBegin,
    TaskEnd,
    Dwell,
    GetStatus,
    SetMovementAuthority,
)
COMMON_REQUESTS: tuple[type[RequestBase], ...] = (
    ClearAlarms,
    GetActiveAlarm,
    GetFeedbackPosJoint,
    GetManipInfo,
    GetSoftLimitJoint,
    GetState,
    ServoOFF,
    ServoON,
    SetSoftLimitJoint,
)
MIDDLE_REQUESTS: tuple[type[RequestBase], ...] = (
    CloseGripper,
    GetBaseOffset,
    GetFeedbackPosCartesian,
    GetMaxSpeedCartesian,
    GetMaxSpeedJoint,
    GetMinAccelTimeCartesian,
    GetMinAccelTimeJoint,
    GetSoftLimitCartesian,
    MoveGripper,
    MoveLinearCartesianAbs,
    MoveLinearCartesianRel,
    MovePTPCartesianAbs,
    MovePTPCartesianRel,
    MovePTPJointAbs,
    MovePTPJointRel,
    OpenGripper,
    Pause,
    Resume,
    Stop,
    SetAccelTimeCartesian,
    SetAccelTimeJoint,
    SetBaseOffset,
    SetControlPointOffset,
    SetMaxSpeedCartesian,
    SetMaxSpeedJoint,
    SetMinAccelTimeCartesian,
    SetMinAccelTimeJoint,
    SetSoftLimitCartesian,
    SetSpeedCartesian,
    SetSpeedJoint,
    MoveCircularCartesianAbs,
    MoveCircularCartesianRel,
    SetHome,
    GetHome,
    GoHome,
)

Request = Annotated[
    Hello
    | TaskBegin
    | TaskEnd
    | Dwell
    | GetStatus
    | SetMovementAuthority
    | ClearAlarms
    | GetActiveAlarm
    | GetFeedbackPosJoint
    | GetManipInfo
    | GetSoftLimitJoint
    | GetState
    | ServoOFF
    | ServoON
    | SetSoftLimitJoint
    | CloseGripper
    | GetBaseOffset
    | GetFeedbackPosCartesian
    | GetMaxSpeedCartesian
    | GetMaxSpeedJoint
    | GetMinAccelTimeCartesian
    | GetMinAccelTimeJoint
    | GetSoftLimitCartesian
    | MoveGripper
    | MoveLinearCartesianAbs
    | MoveLinearCartesianRel
    | MovePTPCartesianAbs
    | MovePTPCartesianRel
    | MovePTPJointAbs
    | MovePTPJointRel
    | OpenGripper
    | Pause
    | Resume
    | Stop
    | SetAccelTimeCartesian
    | SetAccelTimeJoint
    | SetBaseOffset
    | SetControlPointOffset
    | SetMaxSpeedCartesian
    | SetMaxSpeedJoint
    | SetMinAccelTimeCartesian
    | SetMinAccelTimeJoint
    | SetSoftLimitCartesian
    | SetSpeedCartesian
    | SetSpeedJoint
    | MoveCircularCartesianAbs
    | MoveCircularCartesianRel
    | SetHome
    | GetHome
    | GoHome,
    Field(discriminator="op"),
]
"""Any request, discriminated on ``op``."""

REQUEST_TYPES: dict[str, type[RequestBase]] = {
    str(cls.model_fields["op"].default): cls
    for cls in (*EXTENSION_REQUESTS, *COMMON_REQUESTS, *MIDDLE_REQUESTS)
}
"""``op`` -> request class."""

MOTION_OPS: frozenset[str] = frozenset(
    {
        "movePTPCartesianAbs",
        "movePTPCartesianRel",
        "movePTPJointAbs",
        "movePTPJointRel",
        "moveLinearCartesianAbs",
        "moveLinearCartesianRel",
        "moveCircularCartesianAbs",
        "moveCircularCartesianRel",
        "goHome",
        "openGripper",
        "closeGripper",
        "moveGripper",
        "dwell",
        "taskBegin",
        "taskEnd",
    }
)
"""Ops that queue a command on an arm: only the arm's owner may send them (``not_owner``)."""

PLANNER_NOT_IMPLEMENTED: frozenset[str] = frozenset(
    {
        # a controller operation: the planner sends it to controllers, applications do not
        "setMovementAuthority",
        # arcs: no path model of the planner (and so no reservation) follows them; straight
        # lines are served where the arm's path model is linear (the daemon refuses the others)
        "moveCircularCartesianAbs",
        "moveCircularCartesianRel",
        # changing the geometry or limits the planner's cell model was built from
        "setBaseOffset",
        "setControlPointOffset",
        "setSoftLimitCartesian",
        "setSoftLimitJoint",
        "setHome",
        # changing the timing the planner's motion prediction assumes
        "setAccelTimeCartesian",
        "setAccelTimeJoint",
        "setMinAccelTimeCartesian",
        "setMinAccelTimeJoint",
        "setMaxSpeedCartesian",
        "setMaxSpeedJoint",
    }
)
"""Ops the planner daemon answers with ``NOT_IMPLEMENTED`` (-6) on its application side
(docs/protocol.md, "Operation by operation").  A controller may implement any of them."""


# ---------------------------------------------------------------------------------------------
# Replies


def _check_code(rc: ReturnId, code: str) -> None:
    expected = code_name(rc)
    if code != expected:
        raise FieldValueError("code", f"code {code!r} does not match rc {int(rc)} ({expected})")


def _clip(text: str | None, limit: int = MAX_TEXT) -> str | None:
    """``text`` cut to ``limit`` characters (with an ellipsis), so error replies stay valid."""
    if text is None or len(text) <= limit:
        return text
    return text[: limit - 3] + "..."


class Reply(Message):
    """The answer to request ``re``: result code ``rc`` / ``code`` and the op's out parameters.

    ``re`` is None only when the request's id could not be read (malformed line).  Result fields
    are named as MCI's out parameters and present only for the ops that return them.  A bridge
    maps MCI's ``RETURN_ID.comment`` to and from ``error.reason``.
    """

    re: RequestId | None
    rc: ReturnId
    code: str
    error: ErrorInfo | None = None
    # MCI out parameters
    pos: JointPos | CarPosWithElbow | None = None
    """``getFeedbackPosJoint`` (rad) or ``getFeedbackPosCartesian`` (pose in W, m)."""
    state: ULong | None = None
    """``getState`` bit flags (see :mod:`cospace.protocol.codes`)."""
    manipInfo: ManipInfo | None = None
    alarms: Annotated[tuple[Alarm, ...], Field(max_length=MAX_ITEMS)] | None = None
    softLimit: Annotated[tuple[LimitValue, ...], Field(max_length=MAX_JOINTS)] | None = None
    offset: HgMatrix | None = None
    """``getBaseOffset``: ``X_WB`` (m)."""
    speed: CartesianSpeed | DoubleSeq | None = None
    """``getMaxSpeedCartesian`` (m/s, rad/s) or ``getMaxSpeedJoint`` (rad/s per joint)."""
    aclTime: Seconds | None = None
    xLimit: LimitValue | None = None
    yLimit: LimitValue | None = None
    zLimit: LimitValue | None = None
    jointPoint: JointPos | None = None
    """``getHome`` (rad)."""
    # cospace extension
    session: SessionInfo | None = None
    """``hello``'s result."""
    status: PlannerStatus | None = None
    """``getStatus``'s result."""
    t: Seconds | None = None
    """A controller endpoint's reply: its clock (s) when it answered, the same clock as its
    reports' ``t``.  The planner bounds the clock offset from round trips with it (the reply to
    a request sent at planner time ``t_sent`` and received at ``t_received`` was made in
    between), and from that each report's age (``docs/protocol.md`` §7)."""

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        _check_code(self.rc, self.code)
        return self

    @classmethod
    def ok(cls, re: RequestId | None, **results: Any) -> Reply:
        """An ``OK`` reply to ``re`` with the given result fields."""
        return cls(re=re, rc=ReturnId.OK, code=code_name(ReturnId.OK), **results)

    @classmethod
    def fail(
        cls, re: RequestId | None, rc: ReturnId, reason: str, field: str | None = None
    ) -> Reply:
        """An error reply to ``re``; ``field`` names the offending field (dotted path)."""
        if rc == ReturnId.OK:
            raise ValueError("Reply.fail needs an error code, not OK")
        return cls(
            re=re,
            rc=rc,
            code=code_name(rc),
            error=ErrorInfo(field=_clip(field), reason=_clip(reason) or ""),
        )


# ---------------------------------------------------------------------------------------------
# Events (pushed)


class EventBase(Message):
    """Base of every event: ``arm`` it concerns and ``t``, the daemon's monotonic clock in s.

    ``t`` is the planner's time (the daemon's ``loop.time()``); only differences between events
    are meaningful, not its origin.
    """

    arm: Name
    t: Seconds


class AcceptedEvent(EventBase):
    """Command ``cmd`` (the id of the request that sent it) was queued."""

    event: Literal["accepted"] = "accepted"
    cmd: RequestId


class RejectedEvent(EventBase):
    """Command ``cmd`` was refused at submission; nothing of it runs.  (The request's reply
    carries the same ``rc``; observers learn of it from this event.)"""

    event: Literal["rejected"] = "rejected"
    cmd: RequestId
    rc: ReturnId
    code: str
    reason: Text

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        _check_code(self.rc, self.code)
        return self


class WaitingEvent(EventBase):
    """Command ``cmd`` waits: ``reason``, and the arms holding what it needs (``blockedBy``)."""

    event: Literal["waiting"] = "waiting"
    cmd: RequestId
    reason: Text
    blockedBy: Annotated[tuple[Name, ...], Field(max_length=MAX_ITEMS)] = ()


class StartedEvent(EventBase):
    """Command ``cmd`` (or a planner move serving it) was released to the controller.

    ``controllerCmd`` is the id of the controller command; ``origin`` is ``app`` for the
    application's own command, ``wp`` for a planner move to a waiting position,
    ``step_aside`` for a deadlock step-aside and ``return`` for the move back to the arm's last
    commanded pose (or to a via point on the way to ``cmd``'s target).
    """

    event: Literal["started"] = "started"
    cmd: RequestId
    controllerCmd: Label
    origin: Origin = "app"
    target: JointPos | None = None
    """For a planner move (``wp``, ``step_aside``): the configuration it ends in (rad), the
    waiting position or step-aside target; absent for the application's own command."""


class DoneEvent(EventBase):
    """Command ``cmd`` finished."""

    event: Literal["done"] = "done"
    cmd: RequestId


class HeldEvent(EventBase):
    """The planner holds the arm's motion for command ``cmd`` (method ``guarded``: it is about
    to reach space another arm is still leaving): ``reason``."""

    event: Literal["held"] = "held"
    cmd: RequestId
    reason: Text


class ResumedEvent(EventBase):
    """The planner let the arm's held motion for command ``cmd`` go on."""

    event: Literal["resumed"] = "resumed"
    cmd: RequestId


class DisplacedEvent(EventBase):
    """The planner moves the arm away from the pose its application last put it at (a deadlock
    step-aside, controller command ``controllerCmd``, empty when no way back exists and the arm
    keeps its pose as its own): the planner brings it back (``returned``) once the way is free,
    unless the application's next motion is queued first."""

    event: Literal["displaced"] = "displaced"
    controllerCmd: Annotated[str, StringConstraints(strict=True, max_length=MAX_LABEL)]
    origin: Origin
    reason: Text


class ReturnedEvent(EventBase):
    """The arm is back at the pose its application last put it at (return move
    ``controllerCmd`` done)."""

    event: Literal["returned"] = "returned"
    controllerCmd: Label


class FailedEvent(EventBase):
    """Command ``cmd`` ended without completing."""

    event: Literal["failed"] = "failed"
    cmd: RequestId
    rc: ReturnId
    code: str
    reason: Text
    recovered: Bool | None = None
    """True: about a command accepted by an earlier run of the daemon (``daemon_restarted``),
    not one of this session's; absent otherwise."""

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        _check_code(self.rc, self.code)
        return self


class TaskDoneEvent(EventBase):
    """Every command of task ``task`` on ``arm`` is done (paper §3.4 task-finished flag)."""

    event: Literal["taskDone"] = "taskDone"
    task: Label


class ArmStateEvent(EventBase):
    """The arm's planner state changed: ``IDLE``, ``BUSY`` or ``WAIT``."""

    event: Literal["armState"] = "armState"
    state: ArmStateName


class PositionEvent(EventBase):
    """The arm's measured joint position ``pos`` (rad), as last reported by its controller."""

    event: Literal["position"] = "position"
    pos: JointPos
    seq: Seq | None = None


class FaultEvent(EventBase):
    """Something is wrong with ``arm`` (e.g. ``stale_feedback``); releases are held while
    ``active``; a second event with ``active: false`` clears it."""

    event: Literal["fault"] = "fault"
    code: Name
    reason: Text
    active: Bool = True


ElementRanges = Annotated[
    str, StringConstraints(strict=True, max_length=MAX_LINE, pattern=RANGES_PATTERN)
]
"""A set of grid elements as runs (:mod:`cospace.protocol.element_ranges`): base64url of
LEB128 varints, (gap, length) per run."""


class ReservationsEvent(EventBase):
    """cospace extension, to observers only: the common elements ``arm`` holds changed.

    ``seq`` counts these events per arm from 1, one more each time: an observer that sees a
    number other than its last plus one has missed one and must not trust its picture (it can
    reconnect: a new observer session starts with a snapshot).  ``add`` / ``remove``: elements
    gained / freed since event ``seq - 1``; with ``full: true``, ``add`` is everything the arm
    holds as of ``seq`` (a snapshot: replace what was known).  ``count``: elements the arm
    holds with this event applied.  A change too large for one line comes as several events
    with consecutive ``seq``.
    """

    event: Literal["reservations"] = "reservations"
    seq: Seq
    count: Seq
    add: ElementRanges = ""
    remove: ElementRanges = ""
    full: Bool = False


class AuthorityEvent(EventBase):
    """cospace extension, to observers only: a movement authority (method ``guarded``) went to
    ``arm``'s controller: command ``controllerCmd`` may not pass fraction ``limit`` (0..1) of its
    path, reached at configuration ``qLimit`` (rad), for ``ttl`` s unless renewed."""

    event: Literal["authority"] = "authority"
    controllerCmd: Label
    limit: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, le=1.0)]
    qLimit: JointPos
    ttl: Seconds


class ClosingEvent(EventBase):
    """cospace extension: the daemon is about to close this session, with the reason.

    ``arm`` is the session's arm, and absent for a session that has none (it has not said
    ``hello``, or it observes every arm): the event concerns the session, not an arm."""

    event: Literal["closing"] = "closing"
    arm: Name | None = None  # type: ignore[assignment]
    rc: ReturnId
    code: str
    reason: Text

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        _check_code(self.rc, self.code)
        return self


EVENT_TYPES_LIST: tuple[type[EventBase], ...] = (
    AcceptedEvent,
    RejectedEvent,
    WaitingEvent,
    StartedEvent,
    DoneEvent,
    FailedEvent,
    TaskDoneEvent,
    ArmStateEvent,
    PositionEvent,
    FaultEvent,
    ClosingEvent,
    HeldEvent,
    ResumedEvent,
    DisplacedEvent,
    ReturnedEvent,
    ReservationsEvent,
    AuthorityEvent,
)

Event = Annotated[
    AcceptedEvent
    | RejectedEvent
    | WaitingEvent
    | StartedEvent
    | DoneEvent
    | FailedEvent
    | TaskDoneEvent
    | ArmStateEvent
    | PositionEvent
    | FaultEvent
    | ClosingEvent
    | HeldEvent
    | ResumedEvent
    | DisplacedEvent
    | ReturnedEvent
    | ReservationsEvent
    | AuthorityEvent,
    Field(discriminator="event"),
]
"""Any event, discriminated on ``event``."""

EVENT_TYPES: dict[str, type[EventBase]] = {
    str(cls.model_fields["event"].default): cls for cls in EVENT_TYPES_LIST
}
"""``event`` -> event class."""


# ---------------------------------------------------------------------------------------------
# Controller reports (controller -> planner, pushed)


class ReportBase(Message):
    """Base of controller reports: pushed, never answered.  ``arm`` is needed only when one
    connection serves several arms; otherwise the arm is the session's (from ``hello``)."""

    arm: Name | None = None
    t: Seconds
    """When it was measured or happened, on the controller's clock (s); for diagnostics only:
    the planner orders reports by arrival and ``seq``."""


class ReportFeedback(ReportBase):
    """Measured joint position ``pos`` (rad) — ``getFeedbackPosJoint``'s reply, pushed every
    sampling period with a sequence number ``seq`` in measurement order, increasing by one per
    measurement (a report lost on the way leaves a gap; a late one keeps its number)."""

    op: Literal["reportFeedback"] = "reportFeedback"
    seq: Seq
    pos: JointPos


class ReportDone(ReportBase):
    """The command sent as request ``cmd`` finished (motion reached its target, dwell over).

    ``feedbackSeq`` (optional): the ``seq`` of the last ``reportFeedback`` measured before the
    command finished.  Reports numbered up to it show the arm before the end of the command;
    a planner that gets them after this report (a slow link) must not take them for the arm's
    position.
    """

    op: Literal["reportDone"] = "reportDone"
    cmd: RequestId
    feedbackSeq: Seq | None = None


class ReportFailed(ReportBase):
    """The command sent as request ``cmd`` ended without completing: ``rc`` / ``code``, why."""

    op: Literal["reportFailed"] = "reportFailed"
    cmd: RequestId
    rc: ReturnId = ReturnId.NG
    code: str = "NG"
    reason: Text
    feedbackSeq: Seq | None = None
    """As :attr:`ReportDone.feedbackSeq`: the last report measured before the failure."""

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        _check_code(self.rc, self.code)
        return self


class ReportFault(ReportBase):
    """Something is wrong at the controller, e.g. ``collision`` (the ground truth of the
    simulator saw two arms touch); ``active: false`` says it has ended.  ``reason`` says what
    happened for people (which arms, how deep in mm).  Latched faults stay in
    ``getActiveAlarm`` until ``clearAlarms``."""

    op: Literal["reportFault"] = "reportFault"
    code: Name
    reason: Text
    active: Bool = True


REPORT_TYPES_LIST: tuple[type[ReportBase], ...] = (
    ReportFeedback,
    ReportDone,
    ReportFailed,
    ReportFault,
)

Report = Annotated[
    ReportFeedback | ReportDone | ReportFailed | ReportFault, Field(discriminator="op")
]
"""Any controller report, discriminated on ``op``."""

REPORT_TYPES: dict[str, type[ReportBase]] = {
    str(cls.model_fields["op"].default): cls for cls in REPORT_TYPES_LIST
}
"""``op`` -> report class."""

ControllerMessage = Reply | Report
"""What a controller sends: replies to the planner's requests, and reports."""
ServerMessage = Reply | Event
"""What an application or observer receives: replies and events."""
