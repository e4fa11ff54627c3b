from google.rpc import status_pb2 as _status_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DepthEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DEPTH_ENCODING_UNSPECIFIED: _ClassVar[DepthEncoding]
    DEPTH_ENCODING_UINT16: _ClassVar[DepthEncoding]
    DEPTH_ENCODING_FLOAT32: _ClassVar[DepthEncoding]

class DepthUnit(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DEPTH_UNIT_UNSPECIFIED: _ClassVar[DepthUnit]
    DEPTH_UNIT_METRE: _ClassVar[DepthUnit]
    DEPTH_UNIT_MILLIMETRE: _ClassVar[DepthUnit]

class RankKeyKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RANK_KEY_KIND_UNSPECIFIED: _ClassVar[RankKeyKind]
    RANK_KEY_KIND_DENOISING_ERROR: _ClassVar[RankKeyKind]
    RANK_KEY_KIND_SCORE_NORM: _ClassVar[RankKeyKind]
    RANK_KEY_KIND_NOISE_NORM: _ClassVar[RankKeyKind]
    RANK_KEY_KIND_LATENT_DISTANCE: _ClassVar[RankKeyKind]
    RANK_KEY_KIND_JOINT: _ClassVar[RankKeyKind]

class SelectionRule(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SELECTION_RULE_UNSPECIFIED: _ClassVar[SelectionRule]
    SELECTION_RULE_SCORE: _ClassVar[SelectionRule]
    SELECTION_RULE_LATENT: _ClassVar[SelectionRule]
    SELECTION_RULE_JOINT: _ClassVar[SelectionRule]

class TrackingState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TRACKING_STATE_UNSPECIFIED: _ClassVar[TrackingState]
    TRACKING_STATE_INITIALISED: _ClassVar[TrackingState]
    TRACKING_STATE_TRACKED: _ClassVar[TrackingState]
    TRACKING_STATE_RECOVERED: _ClassVar[TrackingState]
    TRACKING_STATE_RESET: _ClassVar[TrackingState]
DEPTH_ENCODING_UNSPECIFIED: DepthEncoding
DEPTH_ENCODING_UINT16: DepthEncoding
DEPTH_ENCODING_FLOAT32: DepthEncoding
DEPTH_UNIT_UNSPECIFIED: DepthUnit
DEPTH_UNIT_METRE: DepthUnit
DEPTH_UNIT_MILLIMETRE: DepthUnit
RANK_KEY_KIND_UNSPECIFIED: RankKeyKind
RANK_KEY_KIND_DENOISING_ERROR: RankKeyKind
RANK_KEY_KIND_SCORE_NORM: RankKeyKind
RANK_KEY_KIND_NOISE_NORM: RankKeyKind
RANK_KEY_KIND_LATENT_DISTANCE: RankKeyKind
RANK_KEY_KIND_JOINT: RankKeyKind
SELECTION_RULE_UNSPECIFIED: SelectionRule
SELECTION_RULE_SCORE: SelectionRule
SELECTION_RULE_LATENT: SelectionRule
SELECTION_RULE_JOINT: SelectionRule
TRACKING_STATE_UNSPECIFIED: TrackingState
TRACKING_STATE_INITIALISED: TrackingState
TRACKING_STATE_TRACKED: TrackingState
TRACKING_STATE_RECOVERED: TrackingState
TRACKING_STATE_RESET: TrackingState

class CameraIntrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "width", "height")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class DepthImage(_message.Message):
    __slots__ = ("encoding", "unit", "scale", "data")
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    UNIT_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    encoding: DepthEncoding
    unit: DepthUnit
    scale: float
    data: bytes
    def __init__(self, encoding: _Optional[_Union[DepthEncoding, str]] = ..., unit: _Optional[_Union[DepthUnit, str]] = ..., scale: _Optional[float] = ..., data: _Optional[bytes] = ...) -> None: ...

class Mask(_message.Message):
    __slots__ = ("raw", "png")
    RAW_FIELD_NUMBER: _ClassVar[int]
    PNG_FIELD_NUMBER: _ClassVar[int]
    raw: bytes
    png: bytes
    def __init__(self, raw: _Optional[bytes] = ..., png: _Optional[bytes] = ...) -> None: ...

class Box(_message.Message):
    __slots__ = ("x", "y", "width", "height")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    x: int
    y: int
    width: int
    height: int
    def __init__(self, x: _Optional[int] = ..., y: _Optional[int] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class ObjectQuery(_message.Message):
    __slots__ = ("object_id", "instance", "mask", "box", "return_mask")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    INSTANCE_FIELD_NUMBER: _ClassVar[int]
    MASK_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    RETURN_MASK_FIELD_NUMBER: _ClassVar[int]
    object_id: int
    instance: int
    mask: Mask
    box: Box
    return_mask: bool
    def __init__(self, object_id: _Optional[int] = ..., instance: _Optional[int] = ..., mask: _Optional[_Union[Mask, _Mapping]] = ..., box: _Optional[_Union[Box, _Mapping]] = ..., return_mask: _Optional[bool] = ...) -> None: ...

class InferenceParams(_message.Message):
    __slots__ = ("particles", "steps", "render_interval", "selection", "num_hypotheses", "seed", "max_modes")
    PARTICLES_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    RENDER_INTERVAL_FIELD_NUMBER: _ClassVar[int]
    SELECTION_FIELD_NUMBER: _ClassVar[int]
    NUM_HYPOTHESES_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    MAX_MODES_FIELD_NUMBER: _ClassVar[int]
    particles: int
    steps: int
    render_interval: int
    selection: SelectionRule
    num_hypotheses: int
    seed: int
    max_modes: int
    def __init__(self, particles: _Optional[int] = ..., steps: _Optional[int] = ..., render_interval: _Optional[int] = ..., selection: _Optional[_Union[SelectionRule, str]] = ..., num_hypotheses: _Optional[int] = ..., seed: _Optional[int] = ..., max_modes: _Optional[int] = ...) -> None: ...

class EstimatePoseRequest(_message.Message):
    __slots__ = ("request_id", "depth", "intrinsics", "objects", "params")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    depth: DepthImage
    intrinsics: CameraIntrinsics
    objects: _containers.RepeatedCompositeFieldContainer[ObjectQuery]
    params: InferenceParams
    def __init__(self, request_id: _Optional[str] = ..., depth: _Optional[_Union[DepthImage, _Mapping]] = ..., intrinsics: _Optional[_Union[CameraIntrinsics, _Mapping]] = ..., objects: _Optional[_Iterable[_Union[ObjectQuery, _Mapping]]] = ..., params: _Optional[_Union[InferenceParams, _Mapping]] = ...) -> None: ...

class TrackingOptions(_message.Message):
    __slots__ = ("warm_start", "start_time", "steps", "lost_score_ratio", "lost_fit_ratio")
    WARM_START_FIELD_NUMBER: _ClassVar[int]
    START_TIME_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    LOST_SCORE_RATIO_FIELD_NUMBER: _ClassVar[int]
    LOST_FIT_RATIO_FIELD_NUMBER: _ClassVar[int]
    warm_start: bool
    start_time: float
    steps: int
    lost_score_ratio: float
    lost_fit_ratio: float
    def __init__(self, warm_start: _Optional[bool] = ..., start_time: _Optional[float] = ..., steps: _Optional[int] = ..., lost_score_ratio: _Optional[float] = ..., lost_fit_ratio: _Optional[float] = ...) -> None: ...

class StreamEstimatePoseRequest(_message.Message):
    __slots__ = ("frame", "tracking")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    TRACKING_FIELD_NUMBER: _ClassVar[int]
    frame: EstimatePoseRequest
    tracking: TrackingOptions
    def __init__(self, frame: _Optional[_Union[EstimatePoseRequest, _Mapping]] = ..., tracking: _Optional[_Union[TrackingOptions, _Mapping]] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("rotation", "translation")
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    rotation: _containers.RepeatedScalarFieldContainer[float]
    translation: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, rotation: _Optional[_Iterable[float]] = ..., translation: _Optional[_Iterable[float]] = ...) -> None: ...

class Hypothesis(_message.Message):
    __slots__ = ("pose", "score_norm", "latent_distance", "rank", "free_space_violation", "rank_key", "rank_key_kind", "denoising_error", "fit_residual")
    POSE_FIELD_NUMBER: _ClassVar[int]
    SCORE_NORM_FIELD_NUMBER: _ClassVar[int]
    LATENT_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    RANK_FIELD_NUMBER: _ClassVar[int]
    FREE_SPACE_VIOLATION_FIELD_NUMBER: _ClassVar[int]
    RANK_KEY_FIELD_NUMBER: _ClassVar[int]
    RANK_KEY_KIND_FIELD_NUMBER: _ClassVar[int]
    DENOISING_ERROR_FIELD_NUMBER: _ClassVar[int]
    FIT_RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    pose: Pose
    score_norm: float
    latent_distance: float
    rank: int
    free_space_violation: float
    rank_key: float
    rank_key_kind: RankKeyKind
    denoising_error: float
    fit_residual: float
    def __init__(self, pose: _Optional[_Union[Pose, _Mapping]] = ..., score_norm: _Optional[float] = ..., latent_distance: _Optional[float] = ..., rank: _Optional[int] = ..., free_space_violation: _Optional[float] = ..., rank_key: _Optional[float] = ..., rank_key_kind: _Optional[_Union[RankKeyKind, str]] = ..., denoising_error: _Optional[float] = ..., fit_residual: _Optional[float] = ...) -> None: ...

class Mode(_message.Message):
    __slots__ = ("pose", "rank", "rank_key", "hypothesis_rank", "support", "fit_residual", "free_space_violation", "indistinguishable_from", "free_axis", "indistinguishable_left_out")
    POSE_FIELD_NUMBER: _ClassVar[int]
    RANK_FIELD_NUMBER: _ClassVar[int]
    RANK_KEY_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESIS_RANK_FIELD_NUMBER: _ClassVar[int]
    SUPPORT_FIELD_NUMBER: _ClassVar[int]
    FIT_RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    FREE_SPACE_VIOLATION_FIELD_NUMBER: _ClassVar[int]
    INDISTINGUISHABLE_FROM_FIELD_NUMBER: _ClassVar[int]
    FREE_AXIS_FIELD_NUMBER: _ClassVar[int]
    INDISTINGUISHABLE_LEFT_OUT_FIELD_NUMBER: _ClassVar[int]
    pose: Pose
    rank: int
    rank_key: float
    hypothesis_rank: int
    support: int
    fit_residual: float
    free_space_violation: float
    indistinguishable_from: _containers.RepeatedScalarFieldContainer[int]
    free_axis: Axis
    indistinguishable_left_out: int
    def __init__(self, pose: _Optional[_Union[Pose, _Mapping]] = ..., rank: _Optional[int] = ..., rank_key: _Optional[float] = ..., hypothesis_rank: _Optional[int] = ..., support: _Optional[int] = ..., fit_residual: _Optional[float] = ..., free_space_violation: _Optional[float] = ..., indistinguishable_from: _Optional[_Iterable[int]] = ..., free_axis: _Optional[_Union[Axis, _Mapping]] = ..., indistinguishable_left_out: _Optional[int] = ...) -> None: ...

class Axis(_message.Message):
    __slots__ = ("direction", "point")
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    POINT_FIELD_NUMBER: _ClassVar[int]
    direction: _containers.RepeatedScalarFieldContainer[float]
    point: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, direction: _Optional[_Iterable[float]] = ..., point: _Optional[_Iterable[float]] = ...) -> None: ...

class NearSymmetries(_message.Message):
    __slots__ = ("turns", "displacement", "free_axis", "free_axis_displacement", "tolerance")
    TURNS_FIELD_NUMBER: _ClassVar[int]
    DISPLACEMENT_FIELD_NUMBER: _ClassVar[int]
    FREE_AXIS_FIELD_NUMBER: _ClassVar[int]
    FREE_AXIS_DISPLACEMENT_FIELD_NUMBER: _ClassVar[int]
    TOLERANCE_FIELD_NUMBER: _ClassVar[int]
    turns: _containers.RepeatedCompositeFieldContainer[Pose]
    displacement: _containers.RepeatedScalarFieldContainer[float]
    free_axis: Axis
    free_axis_displacement: float
    tolerance: float
    def __init__(self, turns: _Optional[_Iterable[_Union[Pose, _Mapping]]] = ..., displacement: _Optional[_Iterable[float]] = ..., free_axis: _Optional[_Union[Axis, _Mapping]] = ..., free_axis_displacement: _Optional[float] = ..., tolerance: _Optional[float] = ...) -> None: ...

class ObjectResult(_message.Message):
    __slots__ = ("object_id", "instance", "status", "hypotheses", "selected_pose", "tracking", "scene_points", "object_renders", "second_look_dropped", "modes", "box", "box_clipped", "mask_png")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    INSTANCE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESES_FIELD_NUMBER: _ClassVar[int]
    SELECTED_POSE_FIELD_NUMBER: _ClassVar[int]
    TRACKING_FIELD_NUMBER: _ClassVar[int]
    SCENE_POINTS_FIELD_NUMBER: _ClassVar[int]
    OBJECT_RENDERS_FIELD_NUMBER: _ClassVar[int]
    SECOND_LOOK_DROPPED_FIELD_NUMBER: _ClassVar[int]
    MODES_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    BOX_CLIPPED_FIELD_NUMBER: _ClassVar[int]
    MASK_PNG_FIELD_NUMBER: _ClassVar[int]
    object_id: int
    instance: int
    status: _status_pb2.Status
    hypotheses: _containers.RepeatedCompositeFieldContainer[Hypothesis]
    selected_pose: Pose
    tracking: TrackingState
    scene_points: int
    object_renders: int
    second_look_dropped: float
    modes: _containers.RepeatedCompositeFieldContainer[Mode]
    box: Box
    box_clipped: bool
    mask_png: bytes
    def __init__(self, object_id: _Optional[int] = ..., instance: _Optional[int] = ..., status: _Optional[_Union[_status_pb2.Status, _Mapping]] = ..., hypotheses: _Optional[_Iterable[_Union[Hypothesis, _Mapping]]] = ..., selected_pose: _Optional[_Union[Pose, _Mapping]] = ..., tracking: _Optional[_Union[TrackingState, str]] = ..., scene_points: _Optional[int] = ..., object_renders: _Optional[int] = ..., second_look_dropped: _Optional[float] = ..., modes: _Optional[_Iterable[_Union[Mode, _Mapping]]] = ..., box: _Optional[_Union[Box, _Mapping]] = ..., box_clipped: _Optional[bool] = ..., mask_png: _Optional[bytes] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("queue_ms", "preprocess_ms", "inference_ms", "total_ms", "batch_requests", "batch_particles", "object_renders")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    PREPROCESS_MS_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_REQUESTS_FIELD_NUMBER: _ClassVar[int]
    BATCH_PARTICLES_FIELD_NUMBER: _ClassVar[int]
    OBJECT_RENDERS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    preprocess_ms: float
    inference_ms: float
    total_ms: float
    batch_requests: int
    batch_particles: int
    object_renders: int
    def __init__(self, queue_ms: _Optional[float] = ..., preprocess_ms: _Optional[float] = ..., inference_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., batch_requests: _Optional[int] = ..., batch_particles: _Optional[int] = ..., object_renders: _Optional[int] = ...) -> None: ...

class EstimatePoseResponse(_message.Message):
    __slots__ = ("request_id", "status", "results", "timing", "params")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    status: _status_pb2.Status
    results: _containers.RepeatedCompositeFieldContainer[ObjectResult]
    timing: Timing
    params: InferenceParams
    def __init__(self, request_id: _Optional[str] = ..., status: _Optional[_Union[_status_pb2.Status, _Mapping]] = ..., results: _Optional[_Iterable[_Union[ObjectResult, _Mapping]]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., params: _Optional[_Union[InferenceParams, _Mapping]] = ...) -> None: ...

class ListObjectsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ObjectInfo(_message.Message):
    __slots__ = ("object_id", "name", "diameter", "symmetric", "bbox_min", "bbox_size", "cloud_points", "near_symmetries")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    DIAMETER_FIELD_NUMBER: _ClassVar[int]
    SYMMETRIC_FIELD_NUMBER: _ClassVar[int]
    BBOX_MIN_FIELD_NUMBER: _ClassVar[int]
    BBOX_SIZE_FIELD_NUMBER: _ClassVar[int]
    CLOUD_POINTS_FIELD_NUMBER: _ClassVar[int]
    NEAR_SYMMETRIES_FIELD_NUMBER: _ClassVar[int]
    object_id: int
    name: str
    diameter: float
    symmetric: bool
    bbox_min: _containers.RepeatedScalarFieldContainer[float]
    bbox_size: _containers.RepeatedScalarFieldContainer[float]
    cloud_points: int
    near_symmetries: NearSymmetries
    def __init__(self, object_id: _Optional[int] = ..., name: _Optional[str] = ..., diameter: _Optional[float] = ..., symmetric: _Optional[bool] = ..., bbox_min: _Optional[_Iterable[float]] = ..., bbox_size: _Optional[_Iterable[float]] = ..., cloud_points: _Optional[int] = ..., near_symmetries: _Optional[_Union[NearSymmetries, _Mapping]] = ...) -> None: ...

class ListObjectsResponse(_message.Message):
    __slots__ = ("objects",)
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    objects: _containers.RepeatedCompositeFieldContainer[ObjectInfo]
    def __init__(self, objects: _Optional[_Iterable[_Union[ObjectInfo, _Mapping]]] = ...) -> None: ...

class GetServerInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "version", "config_json", "metadata", "device")
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    config_json: str
    metadata: _containers.ScalarMap[str, str]
    device: str
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., config_json: _Optional[str] = ..., metadata: _Optional[_Mapping[str, str]] = ..., device: _Optional[str] = ...) -> None: ...

class ServerLimits(_message.Message):
    __slots__ = ("max_particles", "max_steps", "max_objects_per_request", "max_batch_particles", "max_queue_delay_ms", "max_queue_size", "max_receive_message_bytes", "max_send_message_bytes", "min_scene_points", "frame_budget_ms")
    MAX_PARTICLES_FIELD_NUMBER: _ClassVar[int]
    MAX_STEPS_FIELD_NUMBER: _ClassVar[int]
    MAX_OBJECTS_PER_REQUEST_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_PARTICLES_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUE_DELAY_MS_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUE_SIZE_FIELD_NUMBER: _ClassVar[int]
    MAX_RECEIVE_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_SEND_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MIN_SCENE_POINTS_FIELD_NUMBER: _ClassVar[int]
    FRAME_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    max_particles: int
    max_steps: int
    max_objects_per_request: int
    max_batch_particles: int
    max_queue_delay_ms: float
    max_queue_size: int
    max_receive_message_bytes: int
    max_send_message_bytes: int
    min_scene_points: int
    frame_budget_ms: float
    def __init__(self, max_particles: _Optional[int] = ..., max_steps: _Optional[int] = ..., max_objects_per_request: _Optional[int] = ..., max_batch_particles: _Optional[int] = ..., max_queue_delay_ms: _Optional[float] = ..., max_queue_size: _Optional[int] = ..., max_receive_message_bytes: _Optional[int] = ..., max_send_message_bytes: _Optional[int] = ..., min_scene_points: _Optional[int] = ..., frame_budget_ms: _Optional[float] = ...) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("server_version", "model", "objects", "limits", "defaults", "tracking_defaults", "protocol_revision", "preset", "mode_tolerances")
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    OBJECTS_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    DEFAULTS_FIELD_NUMBER: _ClassVar[int]
    TRACKING_DEFAULTS_FIELD_NUMBER: _ClassVar[int]
    PROTOCOL_REVISION_FIELD_NUMBER: _ClassVar[int]
    PRESET_FIELD_NUMBER: _ClassVar[int]
    MODE_TOLERANCES_FIELD_NUMBER: _ClassVar[int]
    server_version: str
    model: ModelInfo
    objects: _containers.RepeatedCompositeFieldContainer[ObjectInfo]
    limits: ServerLimits
    defaults: InferenceParams
    tracking_defaults: TrackingOptions
    protocol_revision: int
    preset: str
    mode_tolerances: ModeTolerances
    def __init__(self, server_version: _Optional[str] = ..., model: _Optional[_Union[ModelInfo, _Mapping]] = ..., objects: _Optional[_Iterable[_Union[ObjectInfo, _Mapping]]] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ..., defaults: _Optional[_Union[InferenceParams, _Mapping]] = ..., tracking_defaults: _Optional[_Union[TrackingOptions, _Mapping]] = ..., protocol_revision: _Optional[int] = ..., preset: _Optional[str] = ..., mode_tolerances: _Optional[_Union[ModeTolerances, _Mapping]] = ...) -> None: ...

class ModeTolerances(_message.Message):
    __slots__ = ("rotation_deg", "translation", "residual", "violation", "near_symmetric_only")
    ROTATION_DEG_FIELD_NUMBER: _ClassVar[int]
    TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    RESIDUAL_FIELD_NUMBER: _ClassVar[int]
    VIOLATION_FIELD_NUMBER: _ClassVar[int]
    NEAR_SYMMETRIC_ONLY_FIELD_NUMBER: _ClassVar[int]
    rotation_deg: float
    translation: float
    residual: float
    violation: float
    near_symmetric_only: bool
    def __init__(self, rotation_deg: _Optional[float] = ..., translation: _Optional[float] = ..., residual: _Optional[float] = ..., violation: _Optional[float] = ..., near_symmetric_only: _Optional[bool] = ...) -> None: ...
