from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Role(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ROLE_UNSPECIFIED: _ClassVar[Role]
    ROLE_VR_HANDLE: _ClassVar[Role]
    ROLE_REAL_ROBOT: _ClassVar[Role]
    ROLE_INSTRUCTOR: _ClassVar[Role]

class TraineeStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TRAINEE_STATUS_UNSPECIFIED: _ClassVar[TraineeStatus]
    TRAINEE_STATUS_WAITING: _ClassVar[TraineeStatus]
    TRAINEE_STATUS_ACTIVE: _ClassVar[TraineeStatus]
    TRAINEE_STATUS_STALE: _ClassVar[TraineeStatus]
    TRAINEE_STATUS_RELEASED: _ClassVar[TraineeStatus]

class SaturationBit(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SATURATION_NONE: _ClassVar[SaturationBit]
    SATURATION_FORCE_X: _ClassVar[SaturationBit]
    SATURATION_FORCE_Y: _ClassVar[SaturationBit]
    SATURATION_FORCE_Z: _ClassVar[SaturationBit]
    SATURATION_TORQUE_X: _ClassVar[SaturationBit]
    SATURATION_TORQUE_Y: _ClassVar[SaturationBit]
    SATURATION_TORQUE_Z: _ClassVar[SaturationBit]

class ErrorCode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ERROR_UNSPECIFIED: _ClassVar[ErrorCode]
    ERROR_NOT_FINITE: _ClassVar[ErrorCode]
    ERROR_NON_UNIT_QUATERNION: _ClassVar[ErrorCode]
    ERROR_POSE_JUMP: _ClassVar[ErrorCode]
    ERROR_STALE_SEQUENCE: _ClassVar[ErrorCode]
    ERROR_UNKNOWN_SESSION: _ClassVar[ErrorCode]
    ERROR_UNKNOWN_TRAINEE: _ClassVar[ErrorCode]
    ERROR_WRONG_SCHEMA_VERSION: _ClassVar[ErrorCode]
    ERROR_TRUNCATED: _ClassVar[ErrorCode]
    ERROR_OVERSIZED: _ClassVar[ErrorCode]
    ERROR_RATE_LIMITED: _ClassVar[ErrorCode]
    ERROR_WRONG_ROLE: _ClassVar[ErrorCode]
    ERROR_BAD_COMMAND: _ClassVar[ErrorCode]
    ERROR_OUT_OF_RANGE: _ClassVar[ErrorCode]
    ERROR_ROTATION_JUMP: _ClassVar[ErrorCode]
ROLE_UNSPECIFIED: Role
ROLE_VR_HANDLE: Role
ROLE_REAL_ROBOT: Role
ROLE_INSTRUCTOR: Role
TRAINEE_STATUS_UNSPECIFIED: TraineeStatus
TRAINEE_STATUS_WAITING: TraineeStatus
TRAINEE_STATUS_ACTIVE: TraineeStatus
TRAINEE_STATUS_STALE: TraineeStatus
TRAINEE_STATUS_RELEASED: TraineeStatus
SATURATION_NONE: SaturationBit
SATURATION_FORCE_X: SaturationBit
SATURATION_FORCE_Y: SaturationBit
SATURATION_FORCE_Z: SaturationBit
SATURATION_TORQUE_X: SaturationBit
SATURATION_TORQUE_Y: SaturationBit
SATURATION_TORQUE_Z: SaturationBit
ERROR_UNSPECIFIED: ErrorCode
ERROR_NOT_FINITE: ErrorCode
ERROR_NON_UNIT_QUATERNION: ErrorCode
ERROR_POSE_JUMP: ErrorCode
ERROR_STALE_SEQUENCE: ErrorCode
ERROR_UNKNOWN_SESSION: ErrorCode
ERROR_UNKNOWN_TRAINEE: ErrorCode
ERROR_WRONG_SCHEMA_VERSION: ErrorCode
ERROR_TRUNCATED: ErrorCode
ERROR_OVERSIZED: ErrorCode
ERROR_RATE_LIMITED: ErrorCode
ERROR_WRONG_ROLE: ErrorCode
ERROR_BAD_COMMAND: ErrorCode
ERROR_OUT_OF_RANGE: ErrorCode
ERROR_ROTATION_JUMP: ErrorCode

class Vec3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("w", "x", "y", "z")
    W_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    w: float
    x: float
    y: float
    z: float
    def __init__(self, w: _Optional[float] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("position", "orientation")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    position: Vec3
    orientation: Quaternion
    def __init__(self, position: _Optional[_Union[Vec3, _Mapping]] = ..., orientation: _Optional[_Union[Quaternion, _Mapping]] = ...) -> None: ...

class Twist(_message.Message):
    __slots__ = ("linear", "angular")
    LINEAR_FIELD_NUMBER: _ClassVar[int]
    ANGULAR_FIELD_NUMBER: _ClassVar[int]
    linear: Vec3
    angular: Vec3
    def __init__(self, linear: _Optional[_Union[Vec3, _Mapping]] = ..., angular: _Optional[_Union[Vec3, _Mapping]] = ...) -> None: ...

class Wrench(_message.Message):
    __slots__ = ("force", "torque")
    FORCE_FIELD_NUMBER: _ClassVar[int]
    TORQUE_FIELD_NUMBER: _ClassVar[int]
    force: Vec3
    torque: Vec3
    def __init__(self, force: _Optional[_Union[Vec3, _Mapping]] = ..., torque: _Optional[_Union[Vec3, _Mapping]] = ...) -> None: ...

class HandlePose(_message.Message):
    __slots__ = ("schema_version", "session", "trainee", "seq", "client_time_ns", "pose", "tracking_valid")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TRAINEE_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CLIENT_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    TRACKING_VALID_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    trainee: str
    seq: int
    client_time_ns: int
    pose: Pose
    tracking_valid: bool
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., trainee: _Optional[str] = ..., seq: _Optional[int] = ..., client_time_ns: _Optional[int] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., tracking_valid: _Optional[bool] = ...) -> None: ...

class MeasuredWrench(_message.Message):
    __slots__ = ("schema_version", "session", "trainee", "seq", "client_time_ns", "wrench")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TRAINEE_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CLIENT_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    WRENCH_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    trainee: str
    seq: int
    client_time_ns: int
    wrench: Wrench
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., trainee: _Optional[str] = ..., seq: _Optional[int] = ..., client_time_ns: _Optional[int] = ..., wrench: _Optional[_Union[Wrench, _Mapping]] = ...) -> None: ...

class WrenchOut(_message.Message):
    __slots__ = ("schema_version", "session", "trainee", "tick", "sim_time", "answers_seq", "answers_client_time_ns", "server_time_ns", "frame", "wrench", "saturation", "status", "proxy_command")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TRAINEE_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    ANSWERS_SEQ_FIELD_NUMBER: _ClassVar[int]
    ANSWERS_CLIENT_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    SERVER_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    WRENCH_FIELD_NUMBER: _ClassVar[int]
    SATURATION_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    PROXY_COMMAND_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    trainee: str
    tick: int
    sim_time: float
    answers_seq: int
    answers_client_time_ns: int
    server_time_ns: int
    frame: str
    wrench: Wrench
    saturation: int
    status: TraineeStatus
    proxy_command: Pose
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., trainee: _Optional[str] = ..., tick: _Optional[int] = ..., sim_time: _Optional[float] = ..., answers_seq: _Optional[int] = ..., answers_client_time_ns: _Optional[int] = ..., server_time_ns: _Optional[int] = ..., frame: _Optional[str] = ..., wrench: _Optional[_Union[Wrench, _Mapping]] = ..., saturation: _Optional[int] = ..., status: _Optional[_Union[TraineeStatus, str]] = ..., proxy_command: _Optional[_Union[Pose, _Mapping]] = ...) -> None: ...

class TraineeState(_message.Message):
    __slots__ = ("trainee", "role", "status", "proxy", "end_effector", "handle", "wrench", "saturation", "last_seq", "energy_to_payload_j", "energy_from_payload_j", "energy_from_hand_j", "energy_stored_j", "energy_balance_rate_w", "generating_energy")
    TRAINEE_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    PROXY_FIELD_NUMBER: _ClassVar[int]
    END_EFFECTOR_FIELD_NUMBER: _ClassVar[int]
    HANDLE_FIELD_NUMBER: _ClassVar[int]
    WRENCH_FIELD_NUMBER: _ClassVar[int]
    SATURATION_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    ENERGY_TO_PAYLOAD_J_FIELD_NUMBER: _ClassVar[int]
    ENERGY_FROM_PAYLOAD_J_FIELD_NUMBER: _ClassVar[int]
    ENERGY_FROM_HAND_J_FIELD_NUMBER: _ClassVar[int]
    ENERGY_STORED_J_FIELD_NUMBER: _ClassVar[int]
    ENERGY_BALANCE_RATE_W_FIELD_NUMBER: _ClassVar[int]
    GENERATING_ENERGY_FIELD_NUMBER: _ClassVar[int]
    trainee: str
    role: Role
    status: TraineeStatus
    proxy: Pose
    end_effector: Pose
    handle: Pose
    wrench: Wrench
    saturation: int
    last_seq: int
    energy_to_payload_j: float
    energy_from_payload_j: float
    energy_from_hand_j: float
    energy_stored_j: float
    energy_balance_rate_w: float
    generating_energy: bool
    def __init__(self, trainee: _Optional[str] = ..., role: _Optional[_Union[Role, str]] = ..., status: _Optional[_Union[TraineeStatus, str]] = ..., proxy: _Optional[_Union[Pose, _Mapping]] = ..., end_effector: _Optional[_Union[Pose, _Mapping]] = ..., handle: _Optional[_Union[Pose, _Mapping]] = ..., wrench: _Optional[_Union[Wrench, _Mapping]] = ..., saturation: _Optional[int] = ..., last_seq: _Optional[int] = ..., energy_to_payload_j: _Optional[float] = ..., energy_from_payload_j: _Optional[float] = ..., energy_from_hand_j: _Optional[float] = ..., energy_stored_j: _Optional[float] = ..., energy_balance_rate_w: _Optional[float] = ..., generating_energy: _Optional[bool] = ...) -> None: ...

class SessionState(_message.Message):
    __slots__ = ("schema_version", "session", "tick", "sim_time", "server_time_ns", "paused", "payload_pose", "payload_twist", "trainees", "team_wrench", "internal_wrench", "recording")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    SERVER_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    PAUSED_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_POSE_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_TWIST_FIELD_NUMBER: _ClassVar[int]
    TRAINEES_FIELD_NUMBER: _ClassVar[int]
    TEAM_WRENCH_FIELD_NUMBER: _ClassVar[int]
    INTERNAL_WRENCH_FIELD_NUMBER: _ClassVar[int]
    RECORDING_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    tick: int
    sim_time: float
    server_time_ns: int
    paused: bool
    payload_pose: Pose
    payload_twist: Twist
    trainees: _containers.RepeatedCompositeFieldContainer[TraineeState]
    team_wrench: Wrench
    internal_wrench: Wrench
    recording: bool
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., tick: _Optional[int] = ..., sim_time: _Optional[float] = ..., server_time_ns: _Optional[int] = ..., paused: _Optional[bool] = ..., payload_pose: _Optional[_Union[Pose, _Mapping]] = ..., payload_twist: _Optional[_Union[Twist, _Mapping]] = ..., trainees: _Optional[_Iterable[_Union[TraineeState, _Mapping]]] = ..., team_wrench: _Optional[_Union[Wrench, _Mapping]] = ..., internal_wrench: _Optional[_Union[Wrench, _Mapping]] = ..., recording: _Optional[bool] = ...) -> None: ...

class Join(_message.Message):
    __slots__ = ("schema_version", "session", "trainee", "role", "client_name")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TRAINEE_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    CLIENT_NAME_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    trainee: str
    role: Role
    client_name: str
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., trainee: _Optional[str] = ..., role: _Optional[_Union[Role, str]] = ..., client_name: _Optional[str] = ...) -> None: ...

class JoinReply(_message.Message):
    __slots__ = ("schema_version", "accepted", "reason", "config_toml")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    CONFIG_TOML_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    accepted: bool
    reason: str
    config_toml: str
    def __init__(self, schema_version: _Optional[int] = ..., accepted: _Optional[bool] = ..., reason: _Optional[str] = ..., config_toml: _Optional[str] = ...) -> None: ...

class SetParameter(_message.Message):
    __slots__ = ("key", "value")
    KEY_FIELD_NUMBER: _ClassVar[int]
    VALUE_FIELD_NUMBER: _ClassVar[int]
    key: str
    value: float
    def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...

class Kick(_message.Message):
    __slots__ = ("wrench", "duration")
    WRENCH_FIELD_NUMBER: _ClassVar[int]
    DURATION_FIELD_NUMBER: _ClassVar[int]
    wrench: Wrench
    duration: float
    def __init__(self, wrench: _Optional[_Union[Wrench, _Mapping]] = ..., duration: _Optional[float] = ...) -> None: ...

class Command(_message.Message):
    __slots__ = ("schema_version", "session", "pause", "resume", "reset", "set_parameter", "kick", "start_recording", "stop_recording")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    PAUSE_FIELD_NUMBER: _ClassVar[int]
    RESUME_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    SET_PARAMETER_FIELD_NUMBER: _ClassVar[int]
    KICK_FIELD_NUMBER: _ClassVar[int]
    START_RECORDING_FIELD_NUMBER: _ClassVar[int]
    STOP_RECORDING_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    pause: bool
    resume: bool
    reset: bool
    set_parameter: SetParameter
    kick: Kick
    start_recording: bool
    stop_recording: bool
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., pause: _Optional[bool] = ..., resume: _Optional[bool] = ..., reset: _Optional[bool] = ..., set_parameter: _Optional[_Union[SetParameter, _Mapping]] = ..., kick: _Optional[_Union[Kick, _Mapping]] = ..., start_recording: _Optional[bool] = ..., stop_recording: _Optional[bool] = ...) -> None: ...

class CommandReply(_message.Message):
    __slots__ = ("schema_version", "ok", "message")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    ok: bool
    message: str
    def __init__(self, schema_version: _Optional[int] = ..., ok: _Optional[bool] = ..., message: _Optional[str] = ...) -> None: ...

class RejectCount(_message.Message):
    __slots__ = ("reason", "count")
    REASON_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    reason: str
    count: int
    def __init__(self, reason: _Optional[str] = ..., count: _Optional[int] = ...) -> None: ...

class TraineeStatusReport(_message.Message):
    __slots__ = ("trainee", "role", "status", "receive_rate_hz", "latency_ms", "rejected", "accepted")
    TRAINEE_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    RECEIVE_RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    LATENCY_MS_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    trainee: str
    role: Role
    status: TraineeStatus
    receive_rate_hz: float
    latency_ms: float
    rejected: _containers.RepeatedCompositeFieldContainer[RejectCount]
    accepted: int
    def __init__(self, trainee: _Optional[str] = ..., role: _Optional[_Union[Role, str]] = ..., status: _Optional[_Union[TraineeStatus, str]] = ..., receive_rate_hz: _Optional[float] = ..., latency_ms: _Optional[float] = ..., rejected: _Optional[_Iterable[_Union[RejectCount, _Mapping]]] = ..., accepted: _Optional[int] = ...) -> None: ...

class Status(_message.Message):
    __slots__ = ("schema_version", "session", "server_id", "tick", "sim_time", "paused", "tick_overruns", "tick_rate_hz", "trainees", "rejected", "recording", "recording_path")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    PAUSED_FIELD_NUMBER: _ClassVar[int]
    TICK_OVERRUNS_FIELD_NUMBER: _ClassVar[int]
    TICK_RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    TRAINEES_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    RECORDING_FIELD_NUMBER: _ClassVar[int]
    RECORDING_PATH_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    server_id: str
    tick: int
    sim_time: float
    paused: bool
    tick_overruns: int
    tick_rate_hz: float
    trainees: _containers.RepeatedCompositeFieldContainer[TraineeStatusReport]
    rejected: _containers.RepeatedCompositeFieldContainer[RejectCount]
    recording: bool
    recording_path: str
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., server_id: _Optional[str] = ..., tick: _Optional[int] = ..., sim_time: _Optional[float] = ..., paused: _Optional[bool] = ..., tick_overruns: _Optional[int] = ..., tick_rate_hz: _Optional[float] = ..., trainees: _Optional[_Iterable[_Union[TraineeStatusReport, _Mapping]]] = ..., rejected: _Optional[_Iterable[_Union[RejectCount, _Mapping]]] = ..., recording: _Optional[bool] = ..., recording_path: _Optional[str] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("schema_version", "session", "trainee", "code", "message", "count")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TRAINEE_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    trainee: str
    code: ErrorCode
    message: str
    count: int
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., trainee: _Optional[str] = ..., code: _Optional[_Union[ErrorCode, str]] = ..., message: _Optional[str] = ..., count: _Optional[int] = ...) -> None: ...

class RecordedInput(_message.Message):
    __slots__ = ("schema_version", "key", "apply_tick", "receive_time_ns", "payload", "accepted", "rejection")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    KEY_FIELD_NUMBER: _ClassVar[int]
    APPLY_TICK_FIELD_NUMBER: _ClassVar[int]
    RECEIVE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REJECTION_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    key: str
    apply_tick: int
    receive_time_ns: int
    payload: bytes
    accepted: bool
    rejection: ErrorCode
    def __init__(self, schema_version: _Optional[int] = ..., key: _Optional[str] = ..., apply_tick: _Optional[int] = ..., receive_time_ns: _Optional[int] = ..., payload: _Optional[bytes] = ..., accepted: _Optional[bool] = ..., rejection: _Optional[_Union[ErrorCode, str]] = ...) -> None: ...

class Checkpoint(_message.Message):
    __slots__ = ("schema_version", "session", "tick", "config_toml", "core_json", "input_sequences", "output_sequences")
    class InputSequencesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    class OutputSequencesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    CONFIG_TOML_FIELD_NUMBER: _ClassVar[int]
    CORE_JSON_FIELD_NUMBER: _ClassVar[int]
    INPUT_SEQUENCES_FIELD_NUMBER: _ClassVar[int]
    OUTPUT_SEQUENCES_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    session: str
    tick: int
    config_toml: str
    core_json: str
    input_sequences: _containers.ScalarMap[str, int]
    output_sequences: _containers.ScalarMap[str, int]
    def __init__(self, schema_version: _Optional[int] = ..., session: _Optional[str] = ..., tick: _Optional[int] = ..., config_toml: _Optional[str] = ..., core_json: _Optional[str] = ..., input_sequences: _Optional[_Mapping[str, int]] = ..., output_sequences: _Optional[_Mapping[str, int]] = ...) -> None: ...
