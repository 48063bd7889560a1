"""The HTTP and WebSocket API of the console (FastAPI; OpenAPI docs at ``/docs``).

Routes are thin adapters: pydantic models validate the edge (field constraints state the
contract), the core (:class:`app.console.runtime.Runtime`) takes plain typed values, and this
module is the only place where :mod:`app.errors` become HTTP status codes. A request that fails
validation changes nothing: a malformed pose never reaches the session, so it never moves the robot.

Every ``/api`` route hangs off one router whose documented error responses (one
:class:`ErrorOut` body for every 4xx) match what the routes and
:mod:`app.console.security` (Host, Origin, token and content-type checks, in front of the whole
application under ``serve``) return; ``tests/e2e/test_schema.py`` (schemathesis against
``serve``) and ``tests/app/console/test_api.py`` hold them to it.
"""

from __future__ import annotations

import itertools
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import pinocchio as pin
from fastapi import APIRouter, FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.params import Depends
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    ValidationError,
    field_validator,
    model_validator,
)
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.console.limits import MAX_BATCH_POSES, BodyLimit, check_stream_message
from app.console.runtime import Runtime
from app.console.security import ROLE_KEY
from app.data.text import LABEL_MAX_LENGTH, LABEL_PATTERN
from app.errors import (
    DuplicateAnswer,
    Faulted,
    InvalidAnswer,
    InvalidLabel,
    InvalidParameter,
    InvalidPose,
    NotFound,
    QuestionnaireNotDue,
    RegistrationError,
    RequestTooLarge,
    SessionStateError,
    SourceConflict,
    StorageError,
    UnknownFrame,
    WandError,
)
from app.experiment.frames import position_wxyz_from_se3, se3_from_matrix, se3_from_position_wxyz
from app.experiment.mapping import MAX_WAND_LENGTH_M, MIN_WAND_LENGTH_M

WEB_ASSETS = Path(__file__).resolve().parents[2] / "web_assets"

#: The frames a pose may be given in; each is converted to the world frame W on arrival.
FrameName = Literal["world", "tracker", "headset", "robot_base"]
ModeName = Literal["direct", "wand", "scaled", "velocity"]

#: The rule of a hand source's name, the same wherever a name arrives (a pose's, a stream's,
#: PUT /api/hand-source): a source the hand is given to must be one that can send poses.
SOURCE_PATTERN = r"^[A-Za-z0-9_.:\-]+$"
SOURCE_MAX_LENGTH = 64
_SOURCE_NAME = re.compile(SOURCE_PATTERN)

Vector3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Quaternion = Annotated[list[float], Field(min_length=4, max_length=4)]
MatrixRow = Annotated[list[float], Field(min_length=4, max_length=4)]
Matrix4 = Annotated[list[MatrixRow], Field(min_length=4, max_length=4)]


class _Edge(BaseModel):
    # NaN and infinity are refused at the edge (pydantic accepts them by default), and so is
    # anything the schema does not say: strict types, so 0 is not a boolean and "1" no number.
    model_config = ConfigDict(allow_inf_nan=False, extra="forbid", strict=True)


class PoseIn(_Edge):
    """One hand pose: a timestamp, the frame it is given in, and the pose."""

    t_s: float = Field(
        ge=0.0,
        description="Capture time in seconds on the sender's clock (recorded, not used to move "
        "the robot: the session timestamps the pose when it arrives).",
    )
    frame: FrameName = Field(
        default="world",
        description="Frame the pose is expressed in; converted to the world frame W on arrival.",
    )
    position_m: Vector3 | None = Field(
        default=None, description="Position of the hand in `frame`, metres (x, y, z)."
    )
    wxyz: Quaternion | None = Field(
        default=None,
        description="Orientation of the hand in `frame` as a unit quaternion in **w, x, y, z** "
        "order (scalar first); refused when its norm is further than 0.01 from 1.",
    )
    source: str = Field(
        default="api",
        min_length=1,
        max_length=SOURCE_MAX_LENGTH,
        pattern=SOURCE_PATTERN,
        description="Name of the hand source (one drives at a time; see PUT /api/hand-source).",
    )
    matrix: Matrix4 | None = Field(
        default=None,
        description="Alternative to position_m + wxyz: the 4x4 homogeneous transform T_frame_hand "
        "(row-major, metres), a proper rigid transform.",
    )

    @model_validator(mode="after")
    def _one_representation(self) -> PoseIn:
        has_pq = self.position_m is not None or self.wxyz is not None
        if self.matrix is not None and has_pq:
            raise ValueError("give either position_m + wxyz or matrix, not both")
        if self.matrix is None and (self.position_m is None or self.wxyz is None):
            raise ValueError("a pose needs both position_m and wxyz, or a 4x4 matrix")
        return self

    def to_se3(self) -> pin.SE3:
        """The pose in its own frame; raises InvalidPose (quaternion norm, rigidity)."""
        if self.matrix is not None:
            return se3_from_matrix(self.matrix)
        return se3_from_position_wxyz(self.position_m, self.wxyz)


class PoseBatchIn(_Edge):
    """Several hand poses, applied in order (timestamps must not decrease)."""

    poses: list[PoseIn] = Field(min_length=1, max_length=MAX_BATCH_POSES)

    @model_validator(mode="after")
    def _ordered(self) -> PoseBatchIn:
        times = [p.t_s for p in self.poses]
        if any(b < a for a, b in itertools.pairwise(times)):
            raise ValueError("poses in a batch must be in non-decreasing t_s order")
        return self


class StreamPoseIn(PoseIn):
    """A pose on the WebSocket stream; ``seq`` is echoed in the acknowledgement."""

    seq: int | None = Field(default=None, ge=0, description="Sequence number, echoed in the ack.")
    source: str | None = Field(  # type: ignore[assignment]
        default=None,
        min_length=1,
        max_length=SOURCE_MAX_LENGTH,
        pattern=SOURCE_PATTERN,
        description="Name of the hand source; without one, each WebSocket connection is a "
        "source of its own (`ws:<n>`), so two unnamed streams never share the hand.",
    )


class PoseAck(BaseModel):
    """The session accepted the pose(s) and updated the desired effector."""

    accepted: int = Field(description="Number of poses taken (followed or held).")
    t_session_s: float = Field(description="Session clock time at which the last one applied.")
    held: int = Field(
        default=0, description="Poses held by the jump guard (too far from the previous one)."
    )
    estopped: bool = Field(
        default=False, description="The robot is emergency-stopped: the poses moved nothing."
    )


class Pose(BaseModel):
    """A pose in the world frame W: position in metres and a wxyz quaternion."""

    position_m: list[float]
    wxyz: list[float]

    @classmethod
    def of(cls, T: pin.SE3 | None) -> Pose | None:
        if T is None:
            return None
        p, q = position_wxyz_from_se3(T)
        return cls(position_m=p.tolist(), wxyz=q.tolist())


class TrialStartIn(_Edge):
    """Start the protocol's next step, or (``practice``) a practice trial."""

    mode: ModeName | None = Field(
        default=None,
        description="Practice: the mode (default the current one). Otherwise, if given, it must "
        "be the next step's (409 otherwise).",
    )
    feedback: StrictBool | None = Field(
        default=None,
        description="Whether the blue cube is shown. Practice: default the current setting; "
        "otherwise, if given, it must be the next step's (409 otherwise).",
    )
    force: StrictBool = Field(
        default=False,
        description="Begin at once instead of waiting for the hand and robot at the start point.",
    )
    practice: StrictBool = Field(
        default=False,
        description="A practice trial (stored with trial number 0; the protocol keeps its "
        "place), even in the next step's condition.",
    )


class ModeIn(_Edge):
    mode: ModeName


class WandLengthIn(_Edge):
    length_m: float = Field(
        ge=MIN_WAND_LENGTH_M,
        le=MAX_WAND_LENGTH_M,
        description="The wand's length, palm to tip (m); the tip slides there, rate-limited. "
        "Practice and free runs only (a protocol trial keeps the layout's wand).",
    )


class FeedbackIn(_Edge):
    visible: StrictBool = Field(
        description="Show (true) or remove (false) the blue desired effector."
    )


#: A participant label: the one rule of app.data.text, stated in the schema.
Label = Annotated[
    str,
    Field(
        min_length=1,
        max_length=LABEL_MAX_LENGTH,
        pattern=LABEL_PATTERN,
        description="Participant label: letters, digits, '_', '.', '-', starting with a letter "
        "or a digit (e.g. P07).",
    ),
]


class HandSourceIn(_Edge):
    source: str | None = Field(
        default=None,
        min_length=1,
        max_length=SOURCE_MAX_LENGTH,
        pattern=SOURCE_PATTERN,
        description="The source that drives the hand from now on (`api`, a stream's name, "
        "`gizmo:<client id>`), named as a pose names its source (letters, digits, `_.:-`, at "
        "most 64 characters); null: whichever sends next.",
    )

    @field_validator("source", mode="before")
    @classmethod
    def _a_name_poses_can_carry(cls, value: Any) -> Any:
        # The schema's constraints say the same; this says it in words, before they run.
        if isinstance(value, str) and not (
            len(value) <= SOURCE_MAX_LENGTH and _SOURCE_NAME.fullmatch(value)
        ):
            shown = value if len(value) <= SOURCE_MAX_LENGTH else value[:SOURCE_MAX_LENGTH] + "…"
            raise ValueError(
                f"{shown!r} is no source a pose can name: a hand source is 1 to "
                f"{SOURCE_MAX_LENGTH} letters, digits, '_', '.', ':' or '-'"
            )
        return value


class ParticipantIn(_Edge):
    label: Label


class ProgressOut(BaseModel):
    """A participant's place in the protocol, from the database."""

    label: str
    known: bool = Field(description="Whether the participant is in the database already.")
    participant_index: int
    trials_done: int
    trials_total: int
    next_step: dict[str, Any] | None = Field(description="{mode, number, feedback}; null: done.")
    questionnaires_owed: int
    summary: str = Field(description='In words: "P03: 1 of 14 trials done, next: ...".')


def _integral(value: Any) -> Any:
    # JSON Schema counts 2.0 as an integer; strict pydantic would not.
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


#: A registration coordinate, m (farther from its frame's origin is no point of this lab).
Coordinate = Annotated[float, Field(ge=-20.0, le=20.0)]
Point3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]

#: The hand source name of the phone or headset pointer page.
POINTER_SOURCE = "pointer"
#: How often the pointer page sends its pose while the hold button is pressed.
POINTER_RATE_HZ = 30.0
#: The pointer page runs only its own inline script and talks only to its own origin.
POINTER_CSP = (
    "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)


class PointerOut(BaseModel):
    source: str
    start_hand: Pose | None
    rate_hz: float


class RegistrationStartIn(_Edge):
    frame: Literal["tracker", "headset"] = Field(
        default="tracker", description="The frame registered to the world frame W."
    )
    points: Annotated[int, BeforeValidator(_integral)] = Field(
        default=6, ge=3, le=6, description="Poses the console moves the arm to (6 recommended)."
    )
    tip_m: Point3 | None = Field(
        default=None,
        description="The tool's tip in its rigid body's frame, m (null: the body's origin).",
    )


class RegistrationPointIn(_Edge):
    tracker_m: Point3 | None = Field(
        default=None,
        description="The tip in the registered frame, m (null: the mean of the tracker's "
        "frames of the last 0.3 s).",
    )
    world_m: Point3 | None = Field(
        default=None,
        description="A marked point's world coordinates, m (null: the robot's effector, which "
        "must be at its registration pose).",
    )


class RegistrationFrameIn(_Edge):
    frame: Literal["tracker", "headset"] = "tracker"


Likert = Annotated[int, Field(ge=-3, le=3), BeforeValidator(_integral)]


class QuestionnaireIn(_Edge):
    """One questionnaire: six answers from -3 (very little) to 3 (very much)."""

    participant: Label
    mode: ModeName
    feedback: StrictBool = Field(
        description="Whether the blue feedback was shown in this condition."
    )
    answers: Annotated[list[Likert], Field(min_length=6, max_length=6)] = Field(
        description="Answers to questions 1..6 (physical effort, cognitive effort, control, "
        "intuitiveness, extension of oneself, global score), integers in [-3, 3]."
    )


class QuestionnaireOut(BaseModel):
    participant: str
    mode: str
    feedback: bool
    answers: list[int]
    submitted_wall: float


class QuestionnaireDue(BaseModel):
    """What the tablet pre-fills: the due questionnaire's condition, else the current one."""

    participant: str
    mode: str
    feedback: bool
    due: bool = Field(description="Whether a questionnaire is due for this condition.")


class FieldError(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ErrorOut(BaseModel):
    """Every error: a message a person can act on (and, for a refused body, each field's)."""

    detail: str
    errors: list[FieldError] | None = None


_ERROR = {"model": ErrorOut}
#: Every error a route under /api can answer with (the security checks' included).
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {**_ERROR, "description": "Refused (unknown Host, or an error of no other kind)."},
    401: {**_ERROR, "description": "Access token missing or wrong."},
    403: {**_ERROR, "description": "Cross-origin request, or a token without this right."},
    404: {**_ERROR, "description": "No such participant."},
    409: {
        **_ERROR,
        "description": "Not possible in the session's state, a duplicate, or a questionnaire "
        "that is not due.",
    },
    413: {**_ERROR, "description": "Request body too large."},
    415: {**_ERROR, "description": "The body is not application/json."},
    422: {**_ERROR, "description": "Invalid input: a field, a pose or an answer."},
    503: {
        **_ERROR,
        "description": "The control loop is in its fault state (the arm is stopped until the "
        "experimenter clears it), or the database cannot be written now.",
    },
}


def _status_of(exc: WandError) -> int:
    if isinstance(
        exc,
        InvalidPose
        | UnknownFrame
        | InvalidAnswer
        | InvalidLabel
        | RegistrationError
        | InvalidParameter,
    ):
        return 422
    if isinstance(exc, Faulted):
        return 503
    if isinstance(exc, RequestTooLarge):
        return 413
    if isinstance(exc, DuplicateAnswer | QuestionnaireNotDue | SessionStateError | SourceConflict):
        return 409
    if isinstance(exc, NotFound):
        return 404
    if isinstance(exc, StorageError):  # the database cannot be written now: try again later
        return 503
    return 400


def _pydantic_message(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors(include_url=False):
        where = ".".join(str(x) for x in err["loc"])
        parts.append(f"{where}: {err['msg']}" if where else err["msg"])
    return "; ".join(parts)


def create_app(host: Runtime, dependencies: Sequence[Depends] = ()) -> FastAPI:
    """The FastAPI application serving ``host``'s session, store and questionnaire page."""
    app = FastAPI(
        title="wand-teleop console API",
        description="Hand poses in, session control, questionnaires. Quaternions are wxyz.",
        version="1",
    )
    api = APIRouter(prefix="/api", dependencies=list(dependencies), responses=ERROR_RESPONSES)
    stream_numbers = itertools.count(1)  # names of the WebSocket streams that give no source

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        # The default handler echoes the input, which fails to encode for NaN or infinity.
        errors = [
            {
                "loc": [x if isinstance(x, int) else str(x) for x in e.get("loc", ())],
                "msg": str(e.get("msg", "")),
                "type": str(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        message = "; ".join(
            f"{'.'.join(str(x) for x in e['loc'][1:]) or 'body'}: {e['msg']}" for e in errors
        )
        return JSONResponse(status_code=422, content={"detail": message, "errors": errors})

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(exc.headers or {})
        documented = app.openapi().get("paths", {}).get(request.url.path)
        if exc.status_code == 405 and documented:
            # Starlette names the methods of the first route on the path only; a path can have
            # several (GET and POST /api/questionnaires): the schema lists them all.
            headers["Allow"] = ", ".join(sorted(m.upper() for m in documented))
        return JSONResponse({"detail": str(exc.detail)}, exc.status_code, headers=headers)

    @app.exception_handler(WandError)
    async def _wand_error(_: Request, exc: WandError) -> JSONResponse:
        return JSONResponse(status_code=_status_of(exc), content={"detail": str(exc)})

    @api.post("/pose", response_model=PoseAck)
    def post_pose(pose: PoseIn) -> PoseAck:
        """Submit one hand pose (503 while the loop is in its fault state)."""
        T_frame_hand = pose.to_se3()  # a malformed pose is a 422, whoever sends it
        host.check_hand_source(pose.source)  # 409 before the pose is converted to W
        ack = host.submit_hand_poses([(pose.frame, T_frame_hand, pose.t_s)], pose.source)
        return PoseAck(accepted=1, t_session_s=ack.t, held=ack.held, estopped=ack.estopped)

    @api.post("/poses", response_model=PoseAck)
    def post_poses(batch: PoseBatchIn) -> PoseAck:
        """Submit a batch of hand poses (at most 1 000, all checked before any is applied)."""
        sources = {p.source for p in batch.poses}
        if len(sources) > 1:
            raise InvalidPose(f"a batch comes from one source, got {sorted(sources)}")
        source = sources.pop()
        poses = [(p.frame, p.to_se3(), p.t_s) for p in batch.poses]  # 422 if malformed
        host.check_hand_source(source)  # 409 before the poses are converted to W
        ack = host.submit_hand_poses(poses, source)
        return PoseAck(
            accepted=len(batch.poses), t_session_s=ack.t, held=ack.held, estopped=ack.estopped
        )

    @api.websocket("/ws/pose")
    async def pose_stream(ws: WebSocket) -> None:
        """Stream of StreamPoseIn JSON messages; each gets ``{"seq", "ok"}`` or an error."""
        await ws.accept()
        # An unnamed stream is this connection: another connection is another source.
        connection_source = f"ws:{next(stream_numbers)}"
        # A pointer's token streams as the source "pointer" only: it can never pose as
        # another source (a tracker's name) to take the hand.
        pointer = ws.scope.get(ROLE_KEY) == "pointer"
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            text, status, error = check_stream_message(message)
            if text is None:
                reply = json.dumps({"seq": None, "ok": False, "status": status, "error": error})
            else:
                reply = _stream_one(host, text, connection_source, pointer)
            try:
                await ws.send_text(reply)
            except (WebSocketDisconnect, RuntimeError):
                return

    @api.get("/pointer")
    def get_pointer() -> PointerOut:
        """What the pointer page needs: the hand pose it starts from (W) and its stream's name."""
        T = host.layout.T_world_hand_start
        return PointerOut(
            source=POINTER_SOURCE,
            start_hand=Pose.of(T),
            rate_hz=POINTER_RATE_HZ,
        )

    @api.get("/state")
    def get_state() -> dict[str, Any]:
        """The session's current state: mode, trial, target, poses (world W), errors, dwell."""
        return host.state()

    @api.post("/trial/start")
    def start_trial(body: TrialStartIn | None = None) -> dict[str, Any]:
        """Start the next trial (mode and feedback default to the protocol's next step)."""
        body = body or TrialStartIn()
        host.start_trial(
            mode=body.mode, feedback=body.feedback, force=body.force, practice=body.practice
        )
        return host.state()

    @api.post("/trial/force-start")
    def force_start() -> dict[str, Any]:
        """Begin the trial that waits for the start point now, wherever the hand is."""
        host.force_start()
        return host.state()

    @api.post("/trial/stop")
    def stop_trial() -> dict[str, Any]:
        """Stop the running trial (it is kept, marked not completed)."""
        host.stop_trial()
        return host.state()

    @api.put("/mode")
    def set_mode(body: ModeIn) -> dict[str, Any]:
        """Switch the mapping (re-anchors, so the desired pose does not jump)."""
        host.set_mode(body.mode)
        return host.state()

    @api.put("/wand-length")
    def set_wand_length(body: WandLengthIn) -> dict[str, Any]:
        """Change the wand's length (practice and free runs); the tip slides there at the
        session's ``wand_length_rate_m_s``, so the desired pose never jumps."""
        host.set_wand_length(body.length_m)
        return host.state()

    @api.put("/feedback")
    def set_feedback(body: FeedbackIn) -> dict[str, Any]:
        """Show or remove the blue desired effector (and the wand); the robot is unaffected."""
        host.set_feedback(body.visible)
        return host.state()

    @api.post("/reanchor")
    def reanchor() -> dict[str, Any]:
        """Re-anchor the mapping on the current hand and desired poses."""
        host.reanchor()
        return host.state()

    @api.post("/estop")
    def emergency_stop() -> dict[str, Any]:
        """Emergency stop: the arm stops and ignores poses until re-armed."""
        host.emergency_stop()
        return host.state()

    @api.post("/rearm")
    def rearm() -> dict[str, Any]:
        """Leave the emergency stop."""
        host.rearm()
        return host.state()

    @api.post("/fault/clear")
    def clear_fault() -> dict[str, Any]:
        """Leave the fault state (the arm holds where it stopped); 409 if there is none."""
        host.clear_fault()
        return host.state()

    @api.post("/fault/drill")
    def fault_drill() -> dict[str, Any]:
        """Make the next control tick fail (a drill of the fault state); poll the state. 409
        in the fault state already (the drill would be dropped)."""
        host.fault_drill()
        return {"requested": True}

    @api.put("/hand-source")
    def set_hand_source(body: HandSourceIn) -> dict[str, Any]:
        """Choose the source that drives the hand (null: whichever sends next)."""
        host.set_hand_source(body.source)
        return host.state()

    registration = host.registration

    @api.get("/registration")
    def get_registration() -> dict[str, Any]:
        """The registration in force per frame (date, residuals, flag) and the procedure's."""
        return registration.status()

    @api.post("/registration/start")
    def start_registration(body: RegistrationStartIn | None = None) -> dict[str, Any]:
        """Begin a registration: the arm moves to the first of its poses (outside a trial)."""
        body = body or RegistrationStartIn()
        return registration.start(body.frame, body.points, body.tip_m)

    @api.post("/registration/point")
    def record_registration_point(body: RegistrationPointIn | None = None) -> dict[str, Any]:
        """Record one point pair (the tool's tip held on the effector); the arm moves on."""
        body = body or RegistrationPointIn()
        return registration.record(body.tracker_m, body.world_m)

    @api.post("/registration/fit")
    def fit_registration() -> dict[str, Any]:
        """Fit the points recorded so far (at least 3): RMS and worst residual."""
        return registration.fit()

    @api.post("/registration/accept")
    def accept_registration() -> dict[str, Any]:
        """Use the fit from now on; stored with the session and reused at the next serve."""
        return registration.accept()

    @api.post("/registration/redo")
    def redo_registration() -> dict[str, Any]:
        """Drop the recorded points and start again at the first pose."""
        return registration.redo()

    @api.post("/registration/cancel")
    def cancel_registration() -> dict[str, Any]:
        """Leave the procedure; the registration in force stays."""
        return registration.cancel()

    @api.post("/registration/acknowledge")
    def acknowledge_registration(body: RegistrationFrameIn | None = None) -> dict[str, Any]:
        """Accept a flagged registration (worst residual over the threshold) for this run."""
        return registration.acknowledge((body or RegistrationFrameIn()).frame)

    @api.put("/participant")
    def set_participant(body: ParticipantIn) -> dict[str, Any]:
        """Select the participant (created on demand) for the following trials."""
        host.set_participant(body.label)
        return host.state()

    @api.get("/participants/{label}/progress", response_model=ProgressOut)
    def get_progress(
        label: Annotated[str, PathParam(pattern=LABEL_PATTERN, max_length=LABEL_MAX_LENGTH)],
    ) -> ProgressOut:
        """Where a participant stands in their protocol (read from the database)."""
        return ProgressOut(**host.participant_progress(label).as_json())

    @api.post("/questionnaires", status_code=201, response_model=QuestionnaireOut)
    def post_questionnaire(body: QuestionnaireIn) -> QuestionnaireOut:
        """Store one due questionnaire (one per participant, mode and feedback condition)."""
        row = host.add_questionnaire(body.participant, body.mode, body.feedback, body.answers)
        return QuestionnaireOut(**row)

    @api.get("/questionnaires/due", response_model=QuestionnaireDue)
    def get_due_questionnaire() -> QuestionnaireDue:
        """The condition the tablet asks about: the due questionnaire's, else the current one."""
        state = host.state()
        due = host.questionnaires_due(state["participant"])
        if due:
            return QuestionnaireDue(
                participant=state["participant"],
                mode=due[0].mode.value,
                feedback=due[0].feedback,
                due=True,
            )
        return QuestionnaireDue(
            participant=state["participant"],
            mode=state["mode"],
            feedback=state["feedback"],
            due=False,
        )

    @api.get("/questionnaires", response_model=list[QuestionnaireOut])
    def get_questionnaires(participant: str | None = None) -> list[QuestionnaireOut]:
        """The stored questionnaires, of one participant or of everyone."""
        return [QuestionnaireOut(**row) for row in host.questionnaires(participant)]

    app.include_router(api)
    # Outermost: a body over the limit is refused before routing, parsing or validation.
    app.add_middleware(BodyLimit)

    @app.get("/questionnaire", response_class=HTMLResponse, include_in_schema=False)
    def questionnaire_page() -> HTMLResponse:
        return HTMLResponse((WEB_ASSETS / "questionnaire.html").read_text(encoding="utf-8"))

    @app.get("/gamepad", response_class=HTMLResponse, include_in_schema=False)
    def gamepad_page() -> HTMLResponse:
        # The console's own page (its token only): a gamepad's axis sets the wand's length,
        # its buttons the mode, through this API.
        return HTMLResponse(
            (WEB_ASSETS / "gamepad.html").read_text(encoding="utf-8"),
            headers={"Content-Security-Policy": POINTER_CSP, "Cache-Control": "no-store"},
        )

    @app.get("/pointer", response_class=HTMLResponse, include_in_schema=False)
    def pointer_page() -> HTMLResponse:
        return HTMLResponse(
            (WEB_ASSETS / "pointer.html").read_text(encoding="utf-8"),
            headers={"Content-Security-Policy": POINTER_CSP, "Cache-Control": "no-store"},
        )

    return app


def _stream_one(host: Runtime, text: str, connection_source: str, pointer: bool = False) -> str:
    """Handle one stream message; errors are reported, the stream stays open. A message
    without a ``source`` counts as the connection's own source; a pointer's is ``pointer``.

    A source other than the active one is answered 409 once its message is parsed into a
    pose (a malformed one is a 422 from anyone), before the pose is converted to W and checked:
    at tracker rates a second stream would otherwise cost the server as much as the one that
    drives, and delay its answers."""
    try:
        # pydantic parses the JSON itself: faster than json.loads + validate at tracker rates.
        pose = StreamPoseIn.model_validate_json(text)
    except ValidationError as exc:
        return _stream_error(text, 422, _pydantic_message(exc))
    source = pose.source or connection_source
    if pointer:
        if pose.source not in (None, POINTER_SOURCE):
            return _stream_refusal(
                pose.seq, 403, f"the pointer's token streams as {POINTER_SOURCE!r} only"
            )
        source = POINTER_SOURCE
    try:
        T_frame_hand = pose.to_se3()  # a malformed pose is a 422, whoever sends it
        host.check_hand_source(source)
        ack = host.submit_hand_poses([(pose.frame, T_frame_hand, pose.t_s)], source)
    except WandError as exc:
        return _stream_refusal(pose.seq, _status_of(exc), str(exc))
    seq = "null" if pose.seq is None else str(pose.seq)
    held = "true" if ack.held else "false"
    estopped = "true" if ack.estopped else "false"
    return f'{{"seq": {seq}, "ok": true, "held": {held}, "estopped": {estopped}}}'


def _stream_refusal(seq: int | None, status: int, message: str) -> str:
    """The error acknowledgement of a parsed message (its ``seq`` is known)."""
    seq_text = "null" if seq is None else str(seq)
    return f'{{"seq": {seq_text}, "ok": false, "status": {status}, "error": {json.dumps(message)}}}'


def _stream_error(text: str, status: int, message: str) -> str:
    """The error acknowledgement of a message that did not parse, echoing ``seq`` when the
    message had a usable one."""
    seq: int | None = None
    try:  # the message passed the size check; the parser stops at its recursion limit
        raw = json.loads(text)
        if isinstance(raw, dict) and isinstance(raw.get("seq"), int):
            seq = raw["seq"]
    except (ValueError, RecursionError):
        pass
    return json.dumps({"seq": seq, "ok": False, "status": status, "error": message})


__all__ = ["ERROR_RESPONSES", "WEB_ASSETS", "ErrorOut", "create_app"]
