from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Iterable as _Iterable, Mapping as _Mapping, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ProcessType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PROCESS_TYPE_UNSPECIFIED: _ClassVar[ProcessType]
    PROCESS_TYPE_FOPDT: _ClassVar[ProcessType]
    PROCESS_TYPE_SOPDT: _ClassVar[ProcessType]

class ItemStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ITEM_STATUS_UNSPECIFIED: _ClassVar[ItemStatus]
    ITEM_STATUS_SUCCESS: _ClassVar[ItemStatus]
    ITEM_STATUS_SAFE: _ClassVar[ItemStatus]
    ITEM_STATUS_UNSAFE: _ClassVar[ItemStatus]
PROCESS_TYPE_UNSPECIFIED: ProcessType
PROCESS_TYPE_FOPDT: ProcessType
PROCESS_TYPE_SOPDT: ProcessType
ITEM_STATUS_UNSPECIFIED: ItemStatus
ITEM_STATUS_SUCCESS: ItemStatus
ITEM_STATUS_SAFE: ItemStatus
ITEM_STATUS_UNSAFE: ItemStatus

class Process(_message.Message):
    __slots__ = ("type", "k", "t", "tau1", "tau2", "theta")
    TYPE_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    TAU1_FIELD_NUMBER: _ClassVar[int]
    TAU2_FIELD_NUMBER: _ClassVar[int]
    THETA_FIELD_NUMBER: _ClassVar[int]
    type: ProcessType
    k: float
    t: float
    tau1: float
    tau2: float
    theta: float
    def __init__(self, type: _Optional[_Union[ProcessType, str]] = ..., k: _Optional[float] = ..., t: _Optional[float] = ..., tau1: _Optional[float] = ..., tau2: _Optional[float] = ..., theta: _Optional[float] = ...) -> None: ...

class Gains(_message.Message):
    __slots__ = ("kp", "ki", "kd")
    KP_FIELD_NUMBER: _ClassVar[int]
    KI_FIELD_NUMBER: _ClassVar[int]
    KD_FIELD_NUMBER: _ClassVar[int]
    kp: float
    ki: float
    kd: float
    def __init__(self, kp: _Optional[float] = ..., ki: _Optional[float] = ..., kd: _Optional[float] = ...) -> None: ...

class Completion(_message.Message):
    __slots__ = ("text", "truncated")
    TEXT_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    text: str
    truncated: bool
    def __init__(self, text: _Optional[str] = ..., truncated: bool = ...) -> None: ...

class ScoreItem(_message.Message):
    __slots__ = ("process", "current", "prev_iae", "group_id", "completion", "gains")
    PROCESS_FIELD_NUMBER: _ClassVar[int]
    CURRENT_FIELD_NUMBER: _ClassVar[int]
    PREV_IAE_FIELD_NUMBER: _ClassVar[int]
    GROUP_ID_FIELD_NUMBER: _ClassVar[int]
    COMPLETION_FIELD_NUMBER: _ClassVar[int]
    GAINS_FIELD_NUMBER: _ClassVar[int]
    process: Process
    current: Gains
    prev_iae: float
    group_id: str
    completion: Completion
    gains: Gains
    def __init__(self, process: _Optional[_Union[Process, _Mapping]] = ..., current: _Optional[_Union[Gains, _Mapping]] = ..., prev_iae: _Optional[float] = ..., group_id: _Optional[str] = ..., completion: _Optional[_Union[Completion, _Mapping]] = ..., gains: _Optional[_Union[Gains, _Mapping]] = ...) -> None: ...

class ScoreRequest(_message.Message):
    __slots__ = ("items",)
    ITEMS_FIELD_NUMBER: _ClassVar[int]
    items: _containers.RepeatedCompositeFieldContainer[ScoreItem]
    def __init__(self, items: _Optional[_Iterable[_Union[ScoreItem, _Mapping]]] = ...) -> None: ...

class Metrics(_message.Message):
    __slots__ = ("finite", "iae", "overshoot_pct", "sse_pct", "settling_time", "settled", "crossings", "t63", "attenuation_ratio", "oscillation_period", "control_rms")
    FINITE_FIELD_NUMBER: _ClassVar[int]
    IAE_FIELD_NUMBER: _ClassVar[int]
    OVERSHOOT_PCT_FIELD_NUMBER: _ClassVar[int]
    SSE_PCT_FIELD_NUMBER: _ClassVar[int]
    SETTLING_TIME_FIELD_NUMBER: _ClassVar[int]
    SETTLED_FIELD_NUMBER: _ClassVar[int]
    CROSSINGS_FIELD_NUMBER: _ClassVar[int]
    T63_FIELD_NUMBER: _ClassVar[int]
    ATTENUATION_RATIO_FIELD_NUMBER: _ClassVar[int]
    OSCILLATION_PERIOD_FIELD_NUMBER: _ClassVar[int]
    CONTROL_RMS_FIELD_NUMBER: _ClassVar[int]
    finite: bool
    iae: float
    overshoot_pct: float
    sse_pct: float
    settling_time: float
    settled: bool
    crossings: int
    t63: float
    attenuation_ratio: float
    oscillation_period: float
    control_rms: float
    def __init__(self, finite: bool = ..., iae: _Optional[float] = ..., overshoot_pct: _Optional[float] = ..., sse_pct: _Optional[float] = ..., settling_time: _Optional[float] = ..., settled: bool = ..., crossings: _Optional[int] = ..., t63: _Optional[float] = ..., attenuation_ratio: _Optional[float] = ..., oscillation_period: _Optional[float] = ..., control_rms: _Optional[float] = ...) -> None: ...

class Stability(_message.Message):
    __slots__ = ("routh_stable", "phase_margin_deg", "crossover_rad_s", "gain_margin", "delay_margin_s")
    ROUTH_STABLE_FIELD_NUMBER: _ClassVar[int]
    PHASE_MARGIN_DEG_FIELD_NUMBER: _ClassVar[int]
    CROSSOVER_RAD_S_FIELD_NUMBER: _ClassVar[int]
    GAIN_MARGIN_FIELD_NUMBER: _ClassVar[int]
    DELAY_MARGIN_S_FIELD_NUMBER: _ClassVar[int]
    routh_stable: bool
    phase_margin_deg: float
    crossover_rad_s: float
    gain_margin: float
    delay_margin_s: float
    def __init__(self, routh_stable: bool = ..., phase_margin_deg: _Optional[float] = ..., crossover_rad_s: _Optional[float] = ..., gain_margin: _Optional[float] = ..., delay_margin_s: _Optional[float] = ...) -> None: ...

class RewardComponents(_message.Message):
    __slots__ = ("r_stab", "r_perf", "r_iae", "r_gain", "r_fmt", "q")
    R_STAB_FIELD_NUMBER: _ClassVar[int]
    R_PERF_FIELD_NUMBER: _ClassVar[int]
    R_IAE_FIELD_NUMBER: _ClassVar[int]
    R_GAIN_FIELD_NUMBER: _ClassVar[int]
    R_FMT_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    r_stab: float
    r_perf: float
    r_iae: float
    r_gain: float
    r_fmt: float
    q: float
    def __init__(self, r_stab: _Optional[float] = ..., r_perf: _Optional[float] = ..., r_iae: _Optional[float] = ..., r_gain: _Optional[float] = ..., r_fmt: _Optional[float] = ..., q: _Optional[float] = ...) -> None: ...

class ScoreResult(_message.Message):
    __slots__ = ("reward", "components", "parsed", "metrics", "stability", "success", "safe", "status", "failure_reason", "group_id")
    REWARD_FIELD_NUMBER: _ClassVar[int]
    COMPONENTS_FIELD_NUMBER: _ClassVar[int]
    PARSED_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    STABILITY_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    SAFE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    FAILURE_REASON_FIELD_NUMBER: _ClassVar[int]
    GROUP_ID_FIELD_NUMBER: _ClassVar[int]
    reward: float
    components: RewardComponents
    parsed: Gains
    metrics: Metrics
    stability: Stability
    success: bool
    safe: bool
    status: ItemStatus
    failure_reason: str
    group_id: str
    def __init__(self, reward: _Optional[float] = ..., components: _Optional[_Union[RewardComponents, _Mapping]] = ..., parsed: _Optional[_Union[Gains, _Mapping]] = ..., metrics: _Optional[_Union[Metrics, _Mapping]] = ..., stability: _Optional[_Union[Stability, _Mapping]] = ..., success: bool = ..., safe: bool = ..., status: _Optional[_Union[ItemStatus, str]] = ..., failure_reason: _Optional[str] = ..., group_id: _Optional[str] = ...) -> None: ...

class SimSettings(_message.Message):
    __slots__ = ("sim_time", "n_samples", "setpoint", "y_bound", "dtype", "max_theta", "features", "sample_interval", "n_grid", "n_bisect")
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    N_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    SETPOINT_FIELD_NUMBER: _ClassVar[int]
    Y_BOUND_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    MAX_THETA_FIELD_NUMBER: _ClassVar[int]
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_INTERVAL_FIELD_NUMBER: _ClassVar[int]
    N_GRID_FIELD_NUMBER: _ClassVar[int]
    N_BISECT_FIELD_NUMBER: _ClassVar[int]
    sim_time: float
    n_samples: int
    setpoint: float
    y_bound: float
    dtype: str
    max_theta: float
    features: bool
    sample_interval: float
    n_grid: int
    n_bisect: int
    def __init__(self, sim_time: _Optional[float] = ..., n_samples: _Optional[int] = ..., setpoint: _Optional[float] = ..., y_bound: _Optional[float] = ..., dtype: _Optional[str] = ..., max_theta: _Optional[float] = ..., features: bool = ..., sample_interval: _Optional[float] = ..., n_grid: _Optional[int] = ..., n_bisect: _Optional[int] = ...) -> None: ...

class CriteriaSettings(_message.Message):
    __slots__ = ("overshoot_pct", "sse_pct", "band", "tail_samples", "peak_prominence", "t63_level")
    OVERSHOOT_PCT_FIELD_NUMBER: _ClassVar[int]
    SSE_PCT_FIELD_NUMBER: _ClassVar[int]
    BAND_FIELD_NUMBER: _ClassVar[int]
    TAIL_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    PEAK_PROMINENCE_FIELD_NUMBER: _ClassVar[int]
    T63_LEVEL_FIELD_NUMBER: _ClassVar[int]
    overshoot_pct: float
    sse_pct: float
    band: float
    tail_samples: int
    peak_prominence: float
    t63_level: float
    def __init__(self, overshoot_pct: _Optional[float] = ..., sse_pct: _Optional[float] = ..., band: _Optional[float] = ..., tail_samples: _Optional[int] = ..., peak_prominence: _Optional[float] = ..., t63_level: _Optional[float] = ...) -> None: ...

class ScoreResponse(_message.Message):
    __slots__ = ("results", "reward_version", "sim", "criteria")
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    REWARD_VERSION_FIELD_NUMBER: _ClassVar[int]
    SIM_FIELD_NUMBER: _ClassVar[int]
    CRITERIA_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[ScoreResult]
    reward_version: str
    sim: SimSettings
    criteria: CriteriaSettings
    def __init__(self, results: _Optional[_Iterable[_Union[ScoreResult, _Mapping]]] = ..., reward_version: _Optional[str] = ..., sim: _Optional[_Union[SimSettings, _Mapping]] = ..., criteria: _Optional[_Union[CriteriaSettings, _Mapping]] = ...) -> None: ...

class SimulateItem(_message.Message):
    __slots__ = ("process", "gains")
    PROCESS_FIELD_NUMBER: _ClassVar[int]
    GAINS_FIELD_NUMBER: _ClassVar[int]
    process: Process
    gains: Gains
    def __init__(self, process: _Optional[_Union[Process, _Mapping]] = ..., gains: _Optional[_Union[Gains, _Mapping]] = ...) -> None: ...

class SimulateRequest(_message.Message):
    __slots__ = ("items", "trajectories", "decimate")
    ITEMS_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    DECIMATE_FIELD_NUMBER: _ClassVar[int]
    items: _containers.RepeatedCompositeFieldContainer[SimulateItem]
    trajectories: bool
    decimate: int
    def __init__(self, items: _Optional[_Iterable[_Union[SimulateItem, _Mapping]]] = ..., trajectories: bool = ..., decimate: _Optional[int] = ...) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("y", "u", "e")
    Y_FIELD_NUMBER: _ClassVar[int]
    U_FIELD_NUMBER: _ClassVar[int]
    E_FIELD_NUMBER: _ClassVar[int]
    y: _containers.RepeatedScalarFieldContainer[float]
    u: _containers.RepeatedScalarFieldContainer[float]
    e: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, y: _Optional[_Iterable[float]] = ..., u: _Optional[_Iterable[float]] = ..., e: _Optional[_Iterable[float]] = ...) -> None: ...

class SimulateResult(_message.Message):
    __slots__ = ("metrics", "stability", "trajectory")
    METRICS_FIELD_NUMBER: _ClassVar[int]
    STABILITY_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    metrics: Metrics
    stability: Stability
    trajectory: Trajectory
    def __init__(self, metrics: _Optional[_Union[Metrics, _Mapping]] = ..., stability: _Optional[_Union[Stability, _Mapping]] = ..., trajectory: _Optional[_Union[Trajectory, _Mapping]] = ...) -> None: ...

class SimulateResponse(_message.Message):
    __slots__ = ("results", "time", "reward_version", "sim", "criteria")
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    TIME_FIELD_NUMBER: _ClassVar[int]
    REWARD_VERSION_FIELD_NUMBER: _ClassVar[int]
    SIM_FIELD_NUMBER: _ClassVar[int]
    CRITERIA_FIELD_NUMBER: _ClassVar[int]
    results: _containers.RepeatedCompositeFieldContainer[SimulateResult]
    time: _containers.RepeatedScalarFieldContainer[float]
    reward_version: str
    sim: SimSettings
    criteria: CriteriaSettings
    def __init__(self, results: _Optional[_Iterable[_Union[SimulateResult, _Mapping]]] = ..., time: _Optional[_Iterable[float]] = ..., reward_version: _Optional[str] = ..., sim: _Optional[_Union[SimSettings, _Mapping]] = ..., criteria: _Optional[_Union[CriteriaSettings, _Mapping]] = ...) -> None: ...
