"""The typed schema of every config group.

Hydra composes YAML from ``conf/``, ``protocols/`` and ``devices/`` (and a lab's own
``--config-dir``); :func:`hilo_protocol.config.load.validate` merges the result into
these dataclasses once, so a wrong type or an unknown key fails with its full key, and
then checks ranges. The rest of the code sees only these plain objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from omegaconf import MISSING


class Leg(StrEnum):
    """A leg, anatomically."""

    left = "left"
    right = "right"


class Condition(StrEnum):
    """The controller used in a non-optimisation trial."""

    no_assistance = "no_assistance"
    baseline = "baseline"
    best = "best"
    last_mean = "last_mean"


class Phase(StrEnum):
    """The parts a study day is made of, in the order the protocol lists them."""

    familiarisation = "familiarisation"
    optimisation = "optimisation"
    validation = "validation"
    final = "final"


class PromptPoint(StrEnum):
    """Where a protocol may ask the operator to confirm before going on."""

    familiarisation = "familiarisation"
    bout = "bout"
    validation = "validation"
    final = "final"


class PathSource(StrEnum):
    """Where the reference path comes from."""

    fourier = "fourier"
    csv = "csv"


class FeedbackLeg(StrEnum):
    """Which leg the participant's feedback page shows."""

    trained = "trained"
    left = "left"
    right = "right"


class CostLegs(StrEnum):
    """Which legs' effort and tracking error the cost covers."""

    trained = "trained"
    both = "both"


@dataclass
class ParticipantConfig:
    """One participant: who they are and how the device is set up for them."""

    id: str = MISSING
    trained_leg: Leg = MISSING
    untrained_stiffness: float = 50.0  # Nm/rad, constant on the other leg
    seed: int = MISSING  # the virtual person the simulator plays for this id
    model: str = "tracking"  # the simulator's human model: tracking | guidance
    age: int | None = None
    mass_kg: float | None = None
    height_m: float | None = None
    sex: str | None = None
    notes: str = ""


@dataclass
class Harmonics:
    """``a0 + Σ a_k cos 2πkφ + b_k sin 2πkφ`` in degrees."""

    a0: float = MISSING
    a: list[float] = MISSING
    b: list[float] = MISSING


@dataclass
class FourierPath:
    """A path given by Fourier coefficients for each joint."""

    hip: Harmonics = field(default_factory=Harmonics)
    knee: Harmonics = field(default_factory=Harmonics)


@dataclass
class JointValues:
    """A value per joint of one leg."""

    hip: float = 0.0
    knee: float = 0.0


@dataclass
class ReferencePathConfig:
    """The reference gait path, and per-participant comfort adjustments."""

    name: str = MISSING
    source: PathSource = PathSource.fourier
    fourier: FourierPath | None = None
    csv_file: str | None = None
    hip_column: str = "hip"
    knee_column: str = "knee"
    points: int = 1000
    # csv: the largest gap (degrees, either joint) between the last and the first row that
    # is bridged; a file whose cycle does not close within it is refused.
    max_closing_gap_deg: float = 10.0
    # A path must be plausible in degrees: each joint spans at least this much over the
    # cycle (a path in radians spans < 3), and no angle passes ±max_abs_angle_deg.
    min_range_of_motion_deg: JointValues = field(default_factory=lambda: JointValues(5.0, 5.0))
    max_abs_angle_deg: float = 180.0
    offset_deg: JointValues = field(default_factory=JointValues)
    scale: JointValues = field(default_factory=lambda: JointValues(1.0, 1.0))


@dataclass
class ControllerConfig:
    """The path controller's parameters (paper Table I)."""

    dead_band_deg: float = 1.0
    critical_damping: float = 10.0
    torque_limit_nm: float = 40.0
    baseline_stiffness: float = 200.0  # K0, Nm/rad
    error_rate_cutoff_hz: float = 8.0  # low-pass of the error rate Δq̇ (0: unfiltered)


@dataclass
class CostConfig:
    """Eq. 1's weights and scales."""

    w_effort: float = 3.0
    w_tracking: float = 1.0
    w_stiffness: float = 0.1
    j_effort_nm: float = 40.0
    j_tracking_deg: float = 2.0
    j_stiffness_nm_per_rad: float = 400.0
    normalisation: str = "squared"
    legs: CostLegs = CostLegs.trained


@dataclass
class OptimizerConfig:
    """The optimiser and its hyperparameters."""

    name: str = "cmaes"
    preset: str = "paper"
    popsize: int = 7
    sigma0: float = 150.0
    mean0: list[float] = field(default_factory=lambda: [200.0, 200.0])
    lower: list[float] = field(default_factory=lambda: [0.0, 0.0])
    upper: list[float] = field(default_factory=lambda: [400.0, 400.0])
    c_mean: float = 1.0
    reevaluations: int = 1  # cmaes_noise: trials of each generation that re-evaluate
    startup_trials: int = 7  # tpe: random trials before the model is used
    surrogate_after: int = 3  # surrogate: generations before the model recommends


@dataclass
class FamiliarisationConfig:
    """Walking with the device before optimising, to learn the task and the feedback."""

    days: list[int] = field(default_factory=lambda: [1, 2])
    duration_s: float = 300.0
    condition: Condition = Condition.baseline
    break_after_s: float = 120.0


@dataclass
class OptimisationConfig:
    """Bouts of trials: one bout is one generation of the optimiser."""

    bouts_per_day: int = 5
    trial_s: float = 60.0
    discard_s: float = 15.0
    break_s: float = 300.0


@dataclass
class ValidationConfig:
    """End-of-day validation trials in randomised order."""

    rounds: int = 3
    trial_s: float = 180.0
    discard_s: float = 15.0
    conditions: list[Condition] = field(default_factory=lambda: [
        Condition.no_assistance, Condition.baseline, Condition.best, Condition.last_mean])
    randomise: bool = True
    break_between_rounds_s: float = 300.0


@dataclass
class FinalTrialConfig:
    """The last trial of a day."""

    condition: Condition = Condition.no_assistance
    trial_s: float = 180.0
    discard_s: float = 15.0


@dataclass
class ProtocolConfig:
    """A study's multi-day timeline."""

    name: str = MISSING
    days: int = 2
    sequence: list[Phase] = field(default_factory=lambda: [
        Phase.familiarisation, Phase.optimisation, Phase.validation, Phase.final])
    familiarisation: FamiliarisationConfig = field(default_factory=FamiliarisationConfig)
    optimisation: OptimisationConfig = field(default_factory=OptimisationConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    final: FinalTrialConfig = field(default_factory=FinalTrialConfig)
    # Where the operator is asked to confirm before going on (any of: familiarisation,
    # bout, validation, final). Without a terminal, prompts continue at once.
    prompts: list[PromptPoint] = field(default_factory=list)
    # Ask the operator to accept or reject each trial when it ends.
    review: bool = False


@dataclass
class DeviceLimitsConfig:
    """Limits the driver's safety envelope enforces on every command (docs/can.md)."""

    max_stiffness: float = 400.0  # Nm/rad
    max_torque_nm: float = 40.0
    hip_angle_deg: list[float] = field(default_factory=lambda: [-60.0, 140.0])  # [min, max]
    knee_angle_deg: list[float] = field(default_factory=lambda: [-30.0, 140.0])
    max_velocity_deg_s: float = 1500.0
    state_timeout_s: float = 0.1  # watchdog: no joint state for this long → safe state
    loop_timeout_s: float = 0.1  # watchdog: host loop silent for this long → safe state
    ramp_s: float = 1.0  # every trial (so every re-arm) ramps torque up over this long
    # a trial that lost more than this fraction of its samples (ticks the device or the
    # loop dropped) is not completed: a device fault, not a scored trial
    max_lost_fraction: float = 0.05


@dataclass
class DeviceConfig:
    """A device profile: which driver, its rate, limits and driver-specific options."""

    name: str = MISSING
    driver: str = MISSING
    rate_hz: float = 100.0
    limits: DeviceLimitsConfig = field(default_factory=DeviceLimitsConfig)
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class FeedbackConfig:
    """The participant's live visual feedback page (docs/feedback.md); off by default."""

    enabled: bool = False
    host: str = "127.0.0.1"  # loopback; 0.0.0.0 serves every machine on the lab's network
    port: int = 8765  # 0: any free port (the page's address is logged at start)
    leg: FeedbackLeg = FeedbackLeg.trained
    show_score: bool = True
    rate_hz: float = 30.0  # updates a second sent to the page


@dataclass
class LslConfig:
    """The session on Lab Streaming Layer for the lab's recorder (docs/lsl.md); off by default."""

    enabled: bool = False  # a marker stream of every journal event
    samples: bool = False  # and a stream of the joint samples at the device rate
    wait_s: float = 0.0  # wait this long at start for a recorder on each stream (0: don't)


@dataclass
class AppConfig:
    """The whole composed configuration of one ``hilo-protocol`` run."""

    participant: ParticipantConfig = MISSING
    path: ReferencePathConfig = field(default_factory=ReferencePathConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    device: DeviceConfig = field(default_factory=DeviceConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    lsl: LslConfig = field(default_factory=LslConfig)
    day: int | str = 1  # a day 1 … protocol.days, or "all": every day in order
    data_dir: str = "data"
    realtime: bool = False
    mode: str = "run"
    console: str = "auto"
    accept_config_change: bool = False
    record: bool = True  # write the session's MCAP recording (docs/recordings.md)
