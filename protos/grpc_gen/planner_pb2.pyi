from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("shape", "data", "dtype")
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    dtype: str
    def __init__(self, shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ..., dtype: _Optional[str] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("queue_s", "encode_s", "compute_s", "total_s")
    QUEUE_S_FIELD_NUMBER: _ClassVar[int]
    ENCODE_S_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_S_FIELD_NUMBER: _ClassVar[int]
    TOTAL_S_FIELD_NUMBER: _ClassVar[int]
    queue_s: float
    encode_s: float
    compute_s: float
    total_s: float
    def __init__(self, queue_s: _Optional[float] = ..., encode_s: _Optional[float] = ..., compute_s: _Optional[float] = ..., total_s: _Optional[float] = ...) -> None: ...

class PlanRequest(_message.Message):
    __slots__ = ("model", "start_image", "start_latent", "goal_image", "goal_latent", "horizon", "samples", "topk", "iterations", "novelty_weight", "seed", "warm_start", "deadline_s", "planner", "planner_options", "novelty_scale", "warm_elites")
    class PlannerOptionsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    MODEL_FIELD_NUMBER: _ClassVar[int]
    START_IMAGE_FIELD_NUMBER: _ClassVar[int]
    START_LATENT_FIELD_NUMBER: _ClassVar[int]
    GOAL_IMAGE_FIELD_NUMBER: _ClassVar[int]
    GOAL_LATENT_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    TOPK_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    NOVELTY_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    WARM_START_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    PLANNER_FIELD_NUMBER: _ClassVar[int]
    PLANNER_OPTIONS_FIELD_NUMBER: _ClassVar[int]
    NOVELTY_SCALE_FIELD_NUMBER: _ClassVar[int]
    WARM_ELITES_FIELD_NUMBER: _ClassVar[int]
    model: str
    start_image: bytes
    start_latent: Tensor
    goal_image: bytes
    goal_latent: Tensor
    horizon: int
    samples: int
    topk: int
    iterations: int
    novelty_weight: float
    seed: int
    warm_start: Tensor
    deadline_s: float
    planner: str
    planner_options: _containers.ScalarMap[str, float]
    novelty_scale: str
    warm_elites: Tensor
    def __init__(self, model: _Optional[str] = ..., start_image: _Optional[bytes] = ..., start_latent: _Optional[_Union[Tensor, _Mapping]] = ..., goal_image: _Optional[bytes] = ..., goal_latent: _Optional[_Union[Tensor, _Mapping]] = ..., horizon: _Optional[int] = ..., samples: _Optional[int] = ..., topk: _Optional[int] = ..., iterations: _Optional[int] = ..., novelty_weight: _Optional[float] = ..., seed: _Optional[int] = ..., warm_start: _Optional[_Union[Tensor, _Mapping]] = ..., deadline_s: _Optional[float] = ..., planner: _Optional[str] = ..., planner_options: _Optional[_Mapping[str, float]] = ..., novelty_scale: _Optional[str] = ..., warm_elites: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class PlanResponse(_message.Message):
    __slots__ = ("model", "actions", "total_cost", "goal_cost", "novelty_cost", "novelty", "iterations", "stop_reason", "seed", "timings", "elites")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_COST_FIELD_NUMBER: _ClassVar[int]
    GOAL_COST_FIELD_NUMBER: _ClassVar[int]
    NOVELTY_COST_FIELD_NUMBER: _ClassVar[int]
    NOVELTY_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    STOP_REASON_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    ELITES_FIELD_NUMBER: _ClassVar[int]
    model: str
    actions: Tensor
    total_cost: float
    goal_cost: float
    novelty_cost: float
    novelty: _containers.RepeatedScalarFieldContainer[float]
    iterations: int
    stop_reason: str
    seed: int
    timings: Timings
    elites: Tensor
    def __init__(self, model: _Optional[str] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ..., total_cost: _Optional[float] = ..., goal_cost: _Optional[float] = ..., novelty_cost: _Optional[float] = ..., novelty: _Optional[_Iterable[float]] = ..., iterations: _Optional[int] = ..., stop_reason: _Optional[str] = ..., seed: _Optional[int] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ..., elites: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class RolloutRequest(_message.Message):
    __slots__ = ("model", "start_image", "start_latent", "actions", "return_latents", "return_frames", "deadline_s")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    START_IMAGE_FIELD_NUMBER: _ClassVar[int]
    START_LATENT_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    RETURN_LATENTS_FIELD_NUMBER: _ClassVar[int]
    RETURN_FRAMES_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    model: str
    start_image: bytes
    start_latent: Tensor
    actions: Tensor
    return_latents: bool
    return_frames: bool
    deadline_s: float
    def __init__(self, model: _Optional[str] = ..., start_image: _Optional[bytes] = ..., start_latent: _Optional[_Union[Tensor, _Mapping]] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ..., return_latents: _Optional[bool] = ..., return_frames: _Optional[bool] = ..., deadline_s: _Optional[float] = ...) -> None: ...

class RolloutResponse(_message.Message):
    __slots__ = ("model", "novelty", "latents", "frames", "timings")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    NOVELTY_FIELD_NUMBER: _ClassVar[int]
    LATENTS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    model: str
    novelty: _containers.RepeatedScalarFieldContainer[float]
    latents: Tensor
    frames: _containers.RepeatedScalarFieldContainer[bytes]
    timings: Timings
    def __init__(self, model: _Optional[str] = ..., novelty: _Optional[_Iterable[float]] = ..., latents: _Optional[_Union[Tensor, _Mapping]] = ..., frames: _Optional[_Iterable[bytes]] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class NoveltyRequest(_message.Message):
    __slots__ = ("model", "latents", "images", "deadline_s")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    LATENTS_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    model: str
    latents: Tensor
    images: _containers.RepeatedScalarFieldContainer[bytes]
    deadline_s: float
    def __init__(self, model: _Optional[str] = ..., latents: _Optional[_Union[Tensor, _Mapping]] = ..., images: _Optional[_Iterable[bytes]] = ..., deadline_s: _Optional[float] = ...) -> None: ...

class NoveltyResponse(_message.Message):
    __slots__ = ("model", "scores", "timings")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    SCORES_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    model: str
    scores: _containers.RepeatedScalarFieldContainer[float]
    timings: Timings
    def __init__(self, model: _Optional[str] = ..., scores: _Optional[_Iterable[float]] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class EncodeRequest(_message.Message):
    __slots__ = ("model", "images", "deadline_s")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    model: str
    images: _containers.RepeatedScalarFieldContainer[bytes]
    deadline_s: float
    def __init__(self, model: _Optional[str] = ..., images: _Optional[_Iterable[bytes]] = ..., deadline_s: _Optional[float] = ...) -> None: ...

class EncodeResponse(_message.Message):
    __slots__ = ("model", "latents", "timings")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    LATENTS_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    model: str
    latents: Tensor
    timings: Timings
    def __init__(self, model: _Optional[str] = ..., latents: _Optional[_Union[Tensor, _Mapping]] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class ModelsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "encoder", "encoder_weights_source", "encoder_weights_sha256", "encoder_random_init", "image_size", "latent_shape", "action_dim", "step_action_dim", "action_low", "action_high", "history", "frameskip", "novelty_train_mean", "training_data_sha256", "novelty_source", "dropout_samples", "dropout_train_mean")
    NAME_FIELD_NUMBER: _ClassVar[int]
    ENCODER_FIELD_NUMBER: _ClassVar[int]
    ENCODER_WEIGHTS_SOURCE_FIELD_NUMBER: _ClassVar[int]
    ENCODER_WEIGHTS_SHA256_FIELD_NUMBER: _ClassVar[int]
    ENCODER_RANDOM_INIT_FIELD_NUMBER: _ClassVar[int]
    IMAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    LATENT_SHAPE_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    STEP_ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_LOW_FIELD_NUMBER: _ClassVar[int]
    ACTION_HIGH_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    FRAMESKIP_FIELD_NUMBER: _ClassVar[int]
    NOVELTY_TRAIN_MEAN_FIELD_NUMBER: _ClassVar[int]
    TRAINING_DATA_SHA256_FIELD_NUMBER: _ClassVar[int]
    NOVELTY_SOURCE_FIELD_NUMBER: _ClassVar[int]
    DROPOUT_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    DROPOUT_TRAIN_MEAN_FIELD_NUMBER: _ClassVar[int]
    name: str
    encoder: str
    encoder_weights_source: str
    encoder_weights_sha256: str
    encoder_random_init: bool
    image_size: int
    latent_shape: _containers.RepeatedScalarFieldContainer[int]
    action_dim: int
    step_action_dim: int
    action_low: _containers.RepeatedScalarFieldContainer[float]
    action_high: _containers.RepeatedScalarFieldContainer[float]
    history: int
    frameskip: int
    novelty_train_mean: float
    training_data_sha256: str
    novelty_source: str
    dropout_samples: int
    dropout_train_mean: float
    def __init__(self, name: _Optional[str] = ..., encoder: _Optional[str] = ..., encoder_weights_source: _Optional[str] = ..., encoder_weights_sha256: _Optional[str] = ..., encoder_random_init: _Optional[bool] = ..., image_size: _Optional[int] = ..., latent_shape: _Optional[_Iterable[int]] = ..., action_dim: _Optional[int] = ..., step_action_dim: _Optional[int] = ..., action_low: _Optional[_Iterable[float]] = ..., action_high: _Optional[_Iterable[float]] = ..., history: _Optional[int] = ..., frameskip: _Optional[int] = ..., novelty_train_mean: _Optional[float] = ..., training_data_sha256: _Optional[str] = ..., novelty_source: _Optional[str] = ..., dropout_samples: _Optional[int] = ..., dropout_train_mean: _Optional[float] = ...) -> None: ...

class ServerLimits(_message.Message):
    __slots__ = ("max_horizon", "max_samples", "max_iterations", "max_batch_samples", "max_rollout_steps", "max_novelty_items", "max_image_side", "max_image_pixels", "max_body_bytes", "max_deadline_s")
    MAX_HORIZON_FIELD_NUMBER: _ClassVar[int]
    MAX_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    MAX_ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    MAX_ROLLOUT_STEPS_FIELD_NUMBER: _ClassVar[int]
    MAX_NOVELTY_ITEMS_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGE_SIDE_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGE_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_BODY_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    max_horizon: int
    max_samples: int
    max_iterations: int
    max_batch_samples: int
    max_rollout_steps: int
    max_novelty_items: int
    max_image_side: int
    max_image_pixels: int
    max_body_bytes: int
    max_deadline_s: float
    def __init__(self, max_horizon: _Optional[int] = ..., max_samples: _Optional[int] = ..., max_iterations: _Optional[int] = ..., max_batch_samples: _Optional[int] = ..., max_rollout_steps: _Optional[int] = ..., max_novelty_items: _Optional[int] = ..., max_image_side: _Optional[int] = ..., max_image_pixels: _Optional[int] = ..., max_body_bytes: _Optional[int] = ..., max_deadline_s: _Optional[float] = ...) -> None: ...

class ModelsResponse(_message.Message):
    __slots__ = ("models", "limits")
    MODELS_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    models: _containers.RepeatedCompositeFieldContainer[ModelInfo]
    limits: ServerLimits
    def __init__(self, models: _Optional[_Iterable[_Union[ModelInfo, _Mapping]]] = ..., limits: _Optional[_Union[ServerLimits, _Mapping]] = ...) -> None: ...
