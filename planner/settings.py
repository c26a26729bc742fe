"""Settings of the planner, defined once: the only source of the CLI's defaults.

Plain frozen dataclasses (no numeric imports), so a command line can show the defaults
without loading a solver. Units: s, m, rad; relative margins are fractions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from planner.errors import BadInput

METHODS = ("ocp", "ipopt", "linear")  # the planning methods, in every command that plans
METHOD_HELP = "ocp: convex planner with IPOPT as fallback; ipopt: IPOPT alone; linear: the paper's interpolation"
DEFAULT_METHOD = "ocp"
PLAN_RATE_HZ = 50.0  # the samples' rate of a plan (Hz) when a command is not told otherwise

@dataclass(frozen=True)
class SocpSettings:
    """Discretization, safety margins and weights of the convex transcription."""

    segments_per_phase: int = 12  # (the quality's Discretization sets it; this is --quality fast's)
    strain_margin: float = 1e-4  # relative, on lambda_min (and 1e-5 on lambda_max)
    stretch_margin: float = 1e-4  # relative, on the elbow-angle stretch bounds
    corridor_margin: float = 1e-4  # m beyond r + clearance
    limit_margin: float = 1e-5  # relative, on v_max, a_max and the elbow rate
    slack_weight: float = 1e3  # s per unit of slack (exact penalty)
    accel_weight: float = 1e-3  # on the integral of the squared channel accelerations
    min_segment_s: float = 0.02
    tau_range: tuple[float, float] = (0.9, 2.0)  # common factor of the fixed-ratio solve
    rate_directions: int = 3  # link directions whose elbow rate is linearized (the others: a spectral bound)
    rate_points: int = 1  # interior points per segment where the elbow rate is imposed, besides the knots
    rate_directions_max: int = 12  # link directions linearized once the reference approaches the others' spectral bound (rate_all_near)
    rate_all_near: float = 0.99  # share of the spectral bound on the directions not linearized the reference may use before rate_directions_max are
    rate_near: float = 0.9  # share of a cheaper elbow-rate bound the reference may use before the next (finally the linearization) is taken (below 1: an active bound always moves on)

    def __post_init__(self) -> None:
        if self.segments_per_phase < 2:
            raise BadInput(f"segments_per_phase: must be >= 2, got {self.segments_per_phase}")
        if self.rate_points < 0:
            raise BadInput(f"rate_points: must be >= 0, got {self.rate_points}")
        if self.rate_directions < 1:
            raise BadInput(f"rate_directions: must be >= 1, got {self.rate_directions}")
        if self.rate_directions_max < self.rate_directions:
            raise BadInput(f"rate_directions_max: must be >= rate_directions ({self.rate_directions}), got {self.rate_directions_max}")
        for name in ("rate_near", "rate_all_near"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise BadInput(f"{name}: must be in (0, 1) (an active bound is used to 1), got {getattr(self, name)}")


@dataclass(frozen=True)
class ScpSettings:
    max_iterations: int = 30
    tol: float = 1e-3  # relative change of the total duration
    coarse_tol: float = 1e-2  # the same where a finer grid will start from the iterate (it converges to tol itself)
    trust: float = 0.3  # initial relative trust region on the phase durations
    max_trust: float = 0.6
    min_trust: float = 1e-3
    angle_trust: float = 0.3  # rad, free goal angles
    slack_tol: float = 1e-6
    continuity_tol: float = 1e-3  # physical velocity jump (m/s) that keeps the trust region growing
    polish_rounds: int = 3
    first_without_slack: bool = True  # the first free SOCP without slack (again with it if that is infeasible); later ones while the reference is feasible
    free_tol: float = 1e-6  # the conic solver's tolerance in the free-duration SOCPs (the plan itself comes from a fixed-ratio one at 1e-8)
    stall_iterations: int = 4  # this many SOCPs in a row with slack left and no progress: stop (the rest of the time goes to the fallback)
    # once the free iterations have a plan (an iterate without slack), they stop in time to leave
    # the polish this many times their longest SOCP, and at least polish_reserve_s (s): an
    # iterate without slack is one fixed-ratio SOCP from a verified plan, which a time limit
    # reached in the next free SOCP would lose
    polish_reserve_socps: float = 1.5
    polish_reserve_s: float = 0.0


@dataclass(frozen=True)
class NlpSettings:
    """Transcription and solver settings."""

    segments_per_phase: int = 10
    jerk_weight: float = 1e-3
    phase_weight: float = 1e-3  # s^-1, on sum T_p^2  # regularization of the minimum-time objective (s per (unit/s^3)^2 s)
    strain_smoothing: float = 1e-3  # of |z2| in the strain bounds; only tightens them
    rate_safety: float = 0.98  # fraction of elbow_rate_max imposed at checkpoints
    limit_safety: float = 1.0  # fraction of v_max and a_max imposed (exact on this grid: speeds linear and accelerations constant per segment)
    strain_margin: float = 2e-3  # relative margin on lambda_min and the elbow stretch bounds
    exact_rate_directions: int = 9
    max_iter: int = 1500
    max_refinements: int = 2  # re-solves with larger margins when sampled limits are exceeded
    retry_min_left_s: float = 4.0  # s; a retry on another grid (a new solver build) starts only with this much time left
    retry_segments: tuple[int, ...] = (8,)  # segments per phase tried when the first solve fails
    tol: float = 1e-6
    min_segment_s: float = 0.02
    mu_strategy: str = "monotone"
    tuned: bool = True  # fixed MUMPS orderings (deterministic); False: IPOPT's defaults as before
    print_level: int = 0
    ipopt_options: tuple[tuple[str, Any], ...] = ()
    disabled: tuple[str, ...] = ()  # constraint families left out (diagnostics and tests only)


class Quality(str, Enum):
    """What a plan's discretization aims at (bench/RESULTS.md says what each reaches):
    ``fast`` — 12 segments per phase, refined where segments are longer than the time to reach
    v_max, up to 24 per phase; ``best`` — 24, refined to half that time, up to 48."""

    FAST = "fast"
    BEST = "best"


@dataclass(frozen=True)
class Discretization:
    """Segments per phase, and the coarse-to-fine refinement: when the segments are longer
    than ``refine_trigger`` x ``refine_ramp_fraction`` x v_max / a_max, the converged plan is
    solved again with segments of ``refine_ramp_fraction`` x v_max / a_max, at most
    ``max_segments_per_phase`` per phase and ``max_segments`` in all; also when the plan has
    fewer than ``min_segments`` in all, on that many."""

    segments_per_phase: int
    refine_ramp_fraction: float
    max_segments_per_phase: int
    max_segments: int
    # 1.5 until 2026-12-21: open-room plans with 1.2-1.5 ramp times per segment stayed up to 2.4 %
    # over the 48-segment solve (a family drawn with a seed of its own, kept outside the project)
    refine_trigger: float = 1.2
    # a plan on fewer segments in all is solved again on this many (a one-phase open-room
    # reshape: cells on arcs under piecewise-constant acceleration lost 1.2-1.3 % to the
    # 48-segment solve on 12 segments of 0.6-0.7 ramp times)
    min_segments: int = 24


DISCRETIZATION = {
    Quality.FAST: Discretization(12, 1.0, 24, 96),
    Quality.BEST: Discretization(24, 0.5, 48, 192),
}


@dataclass(frozen=True)
class PlannerSettings:
    """How ``plan_optimal`` solves. ``time_limit_s`` bounds the solvers (s); the plan's
    document and its verification follow the last solve."""

    quality: Quality = Quality.FAST
    time_limit_s: float = 10.0
    polish: bool = False  # IPOPT from the convex solution, kept when verified and shorter
    fallback: bool = True  # IPOPT when the convex planner gives no verified plan
    map_routes: int = 3  # on a map: routes tried (the next best, away from the failed ones), sharing the time limit
    scp: ScpSettings = field(default_factory=ScpSettings)
    socp: SocpSettings | None = None  # None: SocpSettings with the quality's segment count
    nlp: NlpSettings = field(default_factory=NlpSettings)
    disable_scp: bool = False  # tests and benchmarks: the IPOPT path alone
    refine: bool = True  # coarse-to-fine, as the quality's Discretization says

    @property
    def discretization(self) -> Discretization:
        return DISCRETIZATION[self.quality]

    def socp_settings(self) -> SocpSettings:
        return self.socp or SocpSettings(segments_per_phase=self.discretization.segments_per_phase)


@dataclass(frozen=True)
class WorkBounds:
    """Bounds on the work one request may cause, checked before anything is allocated (CLI
    and service alike; ``planner/formats/bounds.py``). Every violation is a one-line bad input naming
    the field and the bound."""

    max_cells: int = 400
    max_regions: int = 64
    max_vertices: int = 64  # per corridor region
    max_samples: int = 200_000  # samples of one plan (duration x rate + 1)
    min_rate_hz: float = 1.0
    max_rate_hz: float = 1000.0
    max_duration_s: float = 3600.0  # a requested duration (minimum effort, --duration)
    max_extent: float = 1000.0  # coordinates within this many vehicle sizes (circumradius + r) of the origin
    max_json_depth: int = 64  # nesting of a request document
    # maps: the memory a map may take to plan on (MB; the service's workers have --worker-memory-mb 6144 of address
    # space) and the peak the pipeline takes per pixel (decoding, grid, clearance, route graph and search, measured
    # by bench/map_memory_bench.py): the largest map is their quotient, checked from the image's header
    map_memory_mb: int = 3072
    map_bytes_per_pixel: int = 160
    max_map_file_bytes: int = 256 << 20  # a map's image file (a PGM of the largest map is ~13 MB, a plain PGM ~4x that)
    max_map_text_bytes: int = 1 << 20  # a map's YAML or floor-plan file
    # physical ranges of the limits (a vehicle's own; a request may only tighten them)
    v_max: tuple[float, float] = (1e-3, 20.0)  # m/s
    a_max: tuple[float, float] = (1e-3, 50.0)  # m/s^2
    elbow_rate_max: tuple[float, float] = (1e-3, 50.0)  # rad/s
    lambda_max: tuple[float, float] = (1.0, 2.0)
    clearance: tuple[float, float] = (0.0, 5.0)  # m

    @property
    def max_map_pixels(self) -> int:
        """The largest map (pixels) the map memory allows."""
        return (self.map_memory_mb << 20) // self.map_bytes_per_pixel


BOUNDS = WorkBounds()


@dataclass(frozen=True)
class BatchSettings:
    """Batches of plans or requests (``atugv verify``/``atugv plan`` with several inputs).

    Without ``--jobs``, a batch smaller than ``verify_min_tasks`` plans / ``plan_min_tasks``
    requests runs in this process (an embedded cluster takes 2-4 s to start: the time of about
    100 verifications, or of 4 door plans). ``in_flight_per_worker``: tasks handed to the
    cluster ahead of the results, per worker thread (bounds the client's memory: a plan travels
    with its task to a remote cluster). ``allowed_failures``: how often a task may kill the
    worker running it before it is reported failed (the embedded cluster's; a remote
    scheduler uses its own ``distributed.scheduler.allowed-failures``). ``verify_chunk``: plans
    per verification task at most (a door plan takes ~15 ms to verify, a task costs the
    cluster a few ms), fewer so that every worker gets some, and at most ``chunk_bytes`` of plans
    when they travel with the task. ``connect_timeout_s``: to reach a scheduler;
    ``worker_wait_s``: for its first worker; ``close_timeout_s``: for the embedded cluster to
    stop (its workers are killed after it)."""

    verify_min_tasks: int = 64
    plan_min_tasks: int = 4
    in_flight_per_worker: int = 3
    allowed_failures: int = 2
    verify_chunk: int = 16
    chunk_bytes: int = 16 << 20
    connect_timeout_s: float = 10.0
    worker_wait_s: float = 60.0
    close_timeout_s: float = 30.0
