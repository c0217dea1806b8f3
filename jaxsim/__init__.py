"""jaxsim: a batched JAX simulator of PID loops on FOPDT/SOPDT plants, with the S1
response metrics, Routh-Hurwitz and exact-delay margin checks, IMC/SIMC tuning rules
and the gated reward of the paper's S5.

Entry points: :func:`evaluate` (columns in, columns out; mirrored by
``python -m jaxsim evaluate``), :func:`simulate_trajectories`, :func:`simulate`
(one lane, vmap- and grad-friendly) and the parser/tuning helpers. Beyond the
paper's loop, :class:`SimConfig` takes actuator limits with anti-windup, a step load
disturbance and measurement noise (:class:`Actuator`, :class:`LoadDisturbance`,
:class:`MeasurementNoise`); their defaults (None) are the paper's loop.
"""

from .config import (
    Actuator as Actuator,
    Criteria as Criteria,
    LoadDisturbance as LoadDisturbance,
    MeasurementNoise as MeasurementNoise,
    SimConfig as SimConfig,
)
from .evaluate import (
    OUTPUT_COLUMNS as OUTPUT_COLUMNS,
    REWARD_VERSION as REWARD_VERSION,
    EvalConfig as EvalConfig,
    TrajectoryResult as TrajectoryResult,
    controller_iae as controller_iae,
    evaluate as evaluate,
    simulate_metrics as simulate_metrics,
    simulate_trajectories as simulate_trajectories,
    stability_checks as stability_checks,
    warmup as warmup,
)
from .metrics import ResponseMetrics as ResponseMetrics
from .parsing import (
    ParsedCompletion as ParsedCompletion,
    format_gains as format_gains,
    parse_completion as parse_completion,
)
from .plants import Gains as Gains, PlantBatch as PlantBatch
from .reward import (
    FAILURE_REASONS as FAILURE_REASONS,
    group_advantages as group_advantages,
)
from .single import simulate as simulate
from .stability import margins as margins, routh_hurwitz_stable as routh_hurwitz_stable
from .tuning import (
    IMC_MULTIPLIERS as IMC_MULTIPLIERS,
    imc_gains as imc_gains,
    simc_gains as simc_gains,
)

__all__ = [
    "Actuator", "Criteria", "EvalConfig", "FAILURE_REASONS", "Gains", "IMC_MULTIPLIERS",
    "LoadDisturbance", "MeasurementNoise",
    "OUTPUT_COLUMNS", "ParsedCompletion", "PlantBatch", "REWARD_VERSION",
    "ResponseMetrics", "SimConfig", "TrajectoryResult", "controller_iae", "evaluate", "format_gains",
    "group_advantages", "imc_gains", "margins", "parse_completion", "routh_hurwitz_stable",
    "simc_gains", "simulate", "simulate_metrics", "simulate_trajectories",
    "stability_checks", "warmup",
]
