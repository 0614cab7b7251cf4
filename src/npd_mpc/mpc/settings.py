"""Settings of the MPC planner: the ``[strategy]`` table of the MPC kinds of a scenario.

Every parameter has a default, so ``[strategy] kind = "mpc"`` alone is a valid table. Units are
given per field. Weights are dimensionless multipliers of squared quantities in the stage cost.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import ConfigDict, Field, field_validator, model_validator

from ..guidance.settings import GuidanceSettings
from ..validated import ValidatedModel

__all__ = ["MpcSettings"]


class MpcSettings(ValidatedModel):
    """Horizon, cost weights, limits and solver options of the MPC over the locked modes."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["mpc", "mpc-osqp", "mpc-ipopt"] = Field(
        default="mpc", description="Strategy kind; 'mpc-osqp' / 'mpc-ipopt' also fix the solver."
    )
    solver: Literal["osqp", "ipopt"] = Field(
        default="osqp",
        description="Backend: 'osqp' (sequential QPs, one per control step in closed loop) or "
        "'ipopt' (nonlinear programme through CasADi nlpsol). Overridden by kind mpc-osqp/-ipopt.",
    )
    horizon: int = Field(default=20, ge=2, le=400, description="Number of prediction stages H.")
    step: float = Field(
        default=0.1, gt=0.0, le=2.0, description="Prediction step of the first (fine) stages [s]."
    )
    fine_stages: int | None = Field(
        default=None,
        ge=1,
        description="Stages of length `step`; the rest of the horizon uses `coarse_step` (fine "
        "near, coarse far: a longer preview for the same number of stages). None: all stages.",
    )
    coarse_step: float | None = Field(
        default=None,
        gt=0.0,
        le=2.0,
        description="Length of the stages after the first `fine_stages` [s] (None: `step`).",
    )
    solve_period: float | None = Field(
        default=None,
        gt=0.0,
        description="Time between solves in closed loop [s]; None: the prediction step. Called "
        "more often (the scenario's control_period), the controller holds the current stage's "
        "planned input, exactly as the prediction model does; a step after a failed solve always "
        "solves. Set it to the control period to solve at every call.",
    )

    # --- cost -------------------------------------------------------------------------------
    w_track: float = Field(
        default=10.0, ge=0.0, description="Weight on (u_x, u_y) - commanded object velocity, [1/(m/s)^2]."
    )
    w_goal: float = Field(
        default=0.0,
        ge=0.0,
        description="Weight on the object-centre distance to the goal / current waypoint [1/m^2] "
        "(used only when the scenario gives a goal or waypoints).",
    )
    w_internal: float = Field(
        default=0.1, ge=0.0, description="Weight on the internal-mode inputs |u^r|^2 + |u^t|^2."
    )
    w_rate: float = Field(
        default=0.01, ge=0.0, description="Weight on input rates |u_k - u_{k-1}|^2 (all inputs)."
    )
    w_heading: float = Field(
        default=0.5,
        ge=0.0,
        description="Weight on sum_i wrap(phi_i - travel heading)^2, keeps platforms aligned [1/rad^2].",
    )
    w_terminal: float = Field(
        default=1.0, ge=0.0, description="Multiplier of the heading term at the last stage."
    )
    w_slack: float = Field(
        default=1000.0,
        gt=0.0,
        description="Exact L1 penalty per metre of clearance slack (soft obstacle constraints).",
    )
    w_prox: float = Field(
        default=0.0,
        ge=0.0,
        description="Proximal weight on |w - w_bar|^2 in each SQP subproblem (QP backend only): "
        "damps the step and conditions the QP for OSQP; it vanishes at convergence. On "
        "bench-standard 0.01-10 did not shorten the plain MPC's step tail (p95 / median "
        "2.3-3.0 against 2.4 with 0), so it is off.",
    )

    # --- guidance (routes, candidates) -------------------------------------------------------
    guided: bool = Field(
        default=True,
        description="Use the guidance layer: route candidates in distinct homotopy classes and "
        "the 'stay on the line' reconfiguration when the analytic test says it suffices, one "
        "local MPC per candidate (False: the plain MPC tracking the commanded velocity).",
    )
    w_contour: float = Field(
        default=20.0, ge=0.0, description="Weight on a route's cross-track error [1/m^2]."
    )
    w_lag: float = Field(
        default=2.0, ge=0.0, description="Weight on a route's along-track (lag) error [1/m^2]."
    )
    w_line_contour: float = Field(
        default=1000.0,
        ge=0.0,
        description="Cross-track weight of the 'stay on the line' candidate [1/m^2] (heavy: the "
        "object keeps its commanded line while the platforms reconfigure).",
    )
    w_posture: float = Field(
        default=20.0,
        ge=0.0,
        description="Weight pulling each robot the reconfiguration plan moves to its target "
        "shoulder angle alpha_i^d (and its elbow beta_i held) [1/rad^2].",
    )
    w_posture_hold: float = Field(
        default=1.0,
        ge=0.0,
        description="Weight holding the posture of the robots the reconfiguration plan does not "
        "move [1/rad^2].",
    )
    route_speed_max: float = Field(
        default=1.5,
        ge=1.0,
        description="The route speed is the commanded speed stretched by route length / chord "
        "(to keep the commanded progress), at most this multiple of the commanded speed.",
    )
    switch_margin: float = Field(
        default=1.0,
        ge=0.0,
        description="An alternative route replaces the active one only when its estimated "
        "arrival is earlier by this much [s] (hysteresis: no chattering)...",
    )
    switch_confirm: int = Field(
        default=3,
        ge=1,
        description="... on this many consecutive evaluations (or at once when the active "
        "candidate is not usable).",
    )
    candidates_per_step: int = Field(
        default=2,
        ge=1,
        le=10,
        description="Candidates solved per MPC step: the active one in full and up to this "
        "many less one others in turn for comparison, each spread over steps (reference "
        "and clearance rows; linearisation; QP set up; iterations, alternative_phase_iterations "
        "a step); all of them at once when none is usable.",
    )
    alternative_max_iter: int = Field(
        default=25,
        ge=5,
        description="ADMM iteration cap of the candidates solved only for comparison (not the "
        "active one; OSQP backend): a route far from the current plan is a hard QP and not a "
        "switch worth its time.",
    )
    alternative_phase_iterations: int = Field(
        default=10,
        ge=0,
        description="ADMM iterations a comparison's QP runs per control step (OSQP backend; "
        "0: all of alternative_max_iter in one step). A comparison is spread over steps: its "
        "clearance rows, its linearisation, its set-up (factorisation), then its iterations in "
        "phases of this many (OSQP goes on from its own iterate: the same answer), so each step "
        "carries a small part of it. Against 0, on 320 generated runs (seeds 7, 13, 29, 31): "
        "the runs' step p95 / median 1.38-1.41 against 1.55-1.63 (median over each seed's "
        "runs), the same arrivals and contacts; a comparison then ends six steps after it "
        "starts, not three.",
    )
    comparison_wait_iterations: int = Field(
        default=30,
        ge=0,
        description="A step whose active QP took more than this many ADMM iterations does not "
        "advance the comparisons (OSQP backend): their next phase waits for a step with time to "
        "spare, at most comparison_max_wait steps in a row. 0: never wait. Hard steps were "
        "where the comparisons' phases landed (0.7-3.3 ms of them in a hard step against "
        "0.02 ms in a median one, in five generated runs). Against 0 (benchmarks/hard_qps.py): "
        "on 320 generated runs (seeds 7, 13, 29, 31; comparison_max_wait 5) 311 against 307 "
        "runs within both step-time targets (measured), on 80 (seeds 51, 53) 76 against 76 "
        "(modelled 77 against 76); in both the same ADMM iterations, arrivals and clearances.",
    )
    comparison_max_wait: int = Field(
        default=2,
        ge=0,
        description="The most control steps in a row the comparisons wait "
        "(comparison_wait_iterations): in a stretch of hard QPs a comparison still advances "
        "every third step (2), so it takes at most three times as long. On 80 generated runs "
        "(seeds 51, 53) 2 and 5 gave the same figures.",
    )
    switch_reach: float = Field(
        default=2.0,
        gt=0.0,
        description="Routes farther than this from the object centre [m] are not solved for "
        "comparison (they are solved when the active candidate fails).",
    )
    replan_period: float = Field(
        default=1.0,
        gt=0.0,
        description="Time between the guidance layer's re-plans in closed loop [s].",
    )
    guidance: GuidanceSettings = Field(
        default_factory=GuidanceSettings,
        description="The guidance layer's options ([strategy.guidance] table: footprint, "
        "dilation, route search; see npd_mpc.guidance.GuidanceSettings).",
    )

    # --- limits ------------------------------------------------------------------------------
    margin: float = Field(
        default=0.02, ge=-0.5, le=5.0, description="Required clearance of every body pair [m]."
    )
    mu: float = Field(default=0.3, gt=0.0, description="Lower bound on every arm's body-frame X_i [m].")
    alpha_limits: tuple[float, float] = Field(
        default=(-3.0, 3.0), description="Bounds on the shoulder joints alpha_i [rad]."
    )
    beta_limits: tuple[float, float] = Field(
        default=(-3.0, 3.0), description="Bounds on the elbow joints beta_i [rad]."
    )
    u_max: float = Field(default=2.0, gt=0.0, description="Bound on |u_x|, |u_y| [m/s].")
    u_internal_max: float = Field(
        default=3.0, gt=0.0, description="Bound on every |u^r_i| [rad/s] and |u^t_i| [1/s]."
    )
    v_max: float = Field(default=2.0, gt=0.0, description="Bound on every platform speed |v_i| [m/s].")
    w_max: float = Field(default=3.0, gt=0.0, description="Bound on every platform turn rate |w_i| [rad/s].")
    joint_rate_max: float = Field(
        default=3.0, gt=0.0, description="Bound on every joint rate |alpha_dot_i|, |beta_dot_i| [rad/s]."
    )

    # --- clearances --------------------------------------------------------------------------
    pairs_per_stage: int = Field(
        default=8,
        ge=1,
        le=200,
        description="Fixed number K of clearance rows per stage (the K nearest pairs; unused "
        "rows are padded inactive so the QP sparsity never changes).",
    )
    cutoff: float = Field(
        default=0.75, gt=0.0, description="Pairs farther than this (plus the margin) are ignored [m]."
    )
    robot_pairs: bool = Field(default=True, description="Include platform-vs-platform pairs.")
    clearance_refresh: int = Field(
        default=4,
        ge=1,
        le=20,
        description="Closed loop: a predicted point's clearance rows may be reused for up to "
        "this many control steps when the point moved less than reuse_radius (1: re-query every "
        "point every step). The first fresh_stages stages are always re-queried.",
    )
    fresh_stages: int = Field(
        default=3, ge=0, description="Stages always re-queried when rows are reused."
    )
    reuse_radius: float = Field(
        default=0.1,
        gt=0.0,
        description="Largest change of any entry of z [m or rad] for which rows are reused.",
    )
    sample_backoff: float = Field(
        default=0.0,
        ge=0.0,
        description="Tightening of every clearance row for the corner cutting between the "
        "constrained points (stage points and midpoints) [m].",
    )
    midpoints: bool = Field(
        default=True,
        description="Also constrain the clearances half-way between prediction stages (K more "
        "rows per stage): bounds the corner cutting between samples to a quarter.",
    )

    # --- SQP / trust region ------------------------------------------------------------------
    trust_region: float = Field(
        default=0.5, gt=0.0, description="Box trust region on each state change per SQP iteration."
    )
    sqp_iterations: int = Field(
        default=1,
        ge=1,
        le=100,
        description="SQP iterations per control step (1 = real-time iteration).",
    )
    warm_up_iterations: int = Field(
        default=10,
        ge=1,
        le=100,
        description="SQP iterations (up to; the tolerance ends them) of the run's first plan, "
        "solved before the first control step for every candidate (OSQP / qpsolvers backends): "
        "the real-time iteration then starts from a converged plan, as SQP-RTI is initialised. "
        "With 1 it starts from a first linearisation, and the first closed-loop steps can take "
        "the step's whole ADMM budget (the largest step of many runs).",
    )
    plan_iterations: int = Field(
        default=30, ge=1, le=500, description="SQP / outer iterations when planning offline."
    )
    tolerance: float = Field(
        default=1e-4, gt=0.0, description="Convergence tolerance on the step norm when iterating."
    )

    # --- OSQP --------------------------------------------------------------------------------
    osqp_max_iter: int = Field(
        default=4000, ge=10,
        description="OSQP iteration cap per QP offline (npd-mpc plan with qp_solver 'osqp') and "
        "in a new candidate's warm-up; in closed loop, the most the active candidate's QP may go "
        "on to when it stopped at step_max_iter with no iterate to keep (within qp_budget).",
    )
    step_max_iter: int = Field(
        default=150,
        ge=10,
        description="ADMM iterations the active candidate's QP may take in one closed-loop step, "
        "its retry from cold duals included (OSQP backend): the step's deterministic budget "
        "(a warm-started QP takes ~10; 150 bounds the worst step at a few times the median). "
        "A solve stopped by it keeps its iterate if the constraints hold to 10 osqp_eps, else "
        "it goes on up to osqp_max_iter within qp_budget before the controller falls back "
        "(failing at once instead, and handing the duals to the next step's QP, bounds the worst "
        "step but was measured to turn a safe stop in clutter into 40 failed steps).",
    )
    osqp_eps: float = Field(
        default=3e-4, gt=0.0,
        description="OSQP absolute and relative tolerance (also the clearance rows' back-off, "
        "and a budget-stopped iterate is kept when its residual is within 10 x it). 3e-4 with "
        "the duality-gap test off: fewer ADMM iterations round an obstacle than 1e-3 with it on "
        "(the earlier defaults), and smaller slacks (results/osqp_settings.md).",
    )
    osqp_rho: float = Field(default=1.0, gt=0.0, description="OSQP initial ADMM step rho.")
    osqp_scaling: int = Field(
        default=1,
        ge=0,
        le=100,
        description="OSQP Ruiz equilibration passes. Every closed-loop step updates the matrix, "
        "which re-runs them; one pass conditions these QPs about as well as OSQP's default 10 "
        "(same outcomes on the batch families, ~10 % less time per run); 0 is much slower.",
    )
    osqp_scaled_termination: bool = Field(
        default=False,
        description="OSQP's scaled_termination: test the residuals of the equilibrated QP (after "
        "its Ruiz scaling) instead of the original's. On, bench-standard's recorded QPs and those "
        "of four generated runs took fewer ADMM iterations on the hard steps (p95 61 -> 45 on "
        "the bench), but on 320 generated runs (seeds 7, 13, 29, 31) 316 against 314 arrived with "
        "1 contact against 0 (clutter-s31-0011, -0.010 m) and 301 against 305 runs within the "
        "step-tail targets: off.",
    )
    osqp_rho_interval: int = Field(
        default=50, ge=1,
        description="OSQP adaptive_rho_interval (fixed: deterministic runs). 15 and 25 kept more "
        "of 320 generated runs (seeds 7, 13, 29, 31) within the step-tail targets (315 and 313 "
        "against 308) but each touched an obstacle once (clutter-s31-0011, -0.005 m, after its "
        "QPs hit the time limit): 50.",
    )
    osqp_alpha: float = Field(
        default=1.6, gt=0.0, lt=2.0,
        description="OSQP's ADMM relaxation parameter alpha (OSQP's default 1.6). 1.4 took fewer "
        "iterations on the hard QPs and arrived in 315 against 313 of 320 generated runs, but "
        "fewer runs kept their step tails within target (298 against 312): the easy steps get "
        "faster, the hard ones less so.",
    )
    osqp_centred: bool = Field(
        default=False,
        description="Solve each QP in coordinates centred at the object's current position "
        "(OSQP backend; QpData.centred). OSQP's relative tolerance scales with |A w| and the "
        "bounds, which in world coordinates carry the object's position, so off, a scene far "
        "from the world's origin is solved to a looser tolerance. Moved by (100, 100) m, "
        "bench-standard's guided run planned with 2.4 cm of clearance slack off and none on; "
        "on, the moved scenes give the same iterations and inputs as the original. Off by "
        "default because near the origin it tightened the tolerance and cost the tail "
        "targets (at 2e59db7, on: 314 against 316 reference-batch runs within both, the plain "
        "MPC 231 against 240 arrivals, ~0.2 ms more per solve). The results/ figures are with "
        "it off. Turn it on, or move the scene near the origin, when positions are tens of "
        "metres or more.",
    )
    osqp_polish: bool = Field(
        default=False,
        description="Polish each OSQP answer (OSQP's polishing: the KKT system of the active set "
        "ADMM found, solved directly; one more factorisation, ~0.3 ms at N = 3, H = 20). When it "
        "succeeds the answer is the exact QP solution; round an obstacle ADMM's active-set guess "
        "is often wrong and it fails (benchmarks/osqp_settings.py counts it).",
    )
    osqp_dualgap: bool = Field(
        default=False,
        description="OSQP's duality-gap termination test (check_dualgap, OSQP >= 1.0). On, it "
        "sets the hard steps' ADMM iterations (more than off at the same osqp_eps); off, the "
        "primal accuracy comes from osqp_eps (3e-4: smaller slacks than 1e-3 with the test "
        "on). Off at 1e-3 the slacks grow and closed-loop runs touched "
        "obstacles: turn it on when raising osqp_eps.",
    )

    # --- IPOPT -------------------------------------------------------------------------------
    ipopt_max_iter: int = Field(default=100, ge=1, description="IPOPT iteration cap per NLP.")
    ipopt_tol: float = Field(default=1e-6, gt=0.0, description="IPOPT convergence tolerance.")
    ipopt_outer: int = Field(
        default=1,
        ge=1,
        le=50,
        description="Re-linearisations of the clearances per control step (IPOPT backend).",
    )

    # --- failure handling --------------------------------------------------------------------
    max_fallback_steps: int = Field(
        default=5,
        ge=0,
        description="Control steps the shifted previous plan may be replayed after failed "
        "solves before the controller commands a safe stop (all inputs zero).",
    )
    evade_speed: float = Field(
        default=0.5,
        ge=0.0,
        description="Object speed [m/s] of the evasive safe stop: with no usable plan, when a "
        "moving obstacle would touch the standing team within evade_horizon, the team moves "
        "its object (grasp kept) in the direction that touches latest (npd_mpc.mpc.evasion); "
        "0 stands still whatever comes.",
    )
    evade_horizon: float = Field(
        default=3.0, gt=0.0,
        description="Look-ahead of the evasive safe stop's time-to-contact test [s].",
    )
    max_violation: float = Field(
        default=0.05,
        gt=0.0,
        description="A solve whose predicted clearance slack or constraint violation exceeds this "
        "is treated as failed [m].",
    )
    stall_time: float = Field(
        default=3.0,
        gt=0.0,
        description="If the plans make less than blocked_progress of the commanded progress (or "
        "the applied object speed stays below stall_speed) this long while motion is commanded, "
        "the path is blocked: the controller ends the run in a safe stop [s].",
    )
    blocked_progress: float = Field(
        default=0.2,
        ge=0.0,
        le=1.0,
        description="Fraction of the commanded travel over the horizon below which a plan counts "
        "as blocked.",
    )
    stall_speed: float = Field(
        default=0.02, ge=0.0, description="Object speed below which the team counts as stalled [m/s]."
    )
    goal_tolerance: float = Field(
        default=0.05, gt=0.0, description="Distance at which a waypoint / the goal counts as reached [m]."
    )
    seed: int = Field(
        default=0,
        description="Seed of randomised choices. The MPC makes none (runs are deterministic); "
        "kept so batch tools can record one per run.",
    )

    # --- solver choice and real-time budget ------------------------------------------------
    qp_solver: str = Field(
        default="osqp",
        description="QP solver of the QP backend (solver 'osqp'): 'osqp' talks to OSQP directly "
        "(set up once, updated in place, warm-started: the real-time path); any other name is "
        "solved through qpsolvers, e.g. 'piqp', 'clarabel', 'proxqp', 'highs', 'daqp' "
        "(installed with the 'qp' extra; see npd_mpc.mpc.qpsolvers_.available()).",
    )
    qp_budget: float = Field(
        default=1.0,
        gt=0.0,
        le=10.0,
        description="Wall time the QP solves of one closed-loop step may take together, as a "
        "fraction of the solve period (solve_period, default step): by default a step's QPs "
        "never take longer than the period; each of a step's candidate QPs gets an equal share "
        "as OSQP's time limit (wall clock: hit only on a loaded machine or a hard QP, where "
        "runs then depend on the machine; not the solves before the first step or of a new "
        "candidate, which osqp_max_iter bounds). A solve stopped by it (or by "
        "step_max_iter) keeps its iterate only if the constraints hold to 10 osqp_eps, else "
        "the controller falls back to its shifted plan or a safe stop.",
    )
    nlp_method: Literal["ipopt", "sqp-rti", "fatrop"] = Field(
        default="ipopt",
        description="Method of the NLP backend (solver 'ipopt'): 'ipopt' (interior point to "
        "convergence), 'sqp-rti' (CasADi sqpmethod, one Gauss-Newton SQP iteration per solve "
        "with the stage-structured QP solved by HPIPM: the real-time iteration), 'fatrop' "
        "(the stage-structured interior-point solver, to convergence). Same problem.",
    )

    @field_validator("qp_solver")
    @classmethod
    def _known_qp_solver(cls, name: str) -> str:
        if name == "osqp":  # (the default: nothing else to load)
            return name
        from .qpsolvers_ import check_qp_solver

        return check_qp_solver(name)

    @model_validator(mode="after")
    def _check(self) -> MpcSettings:
        for name in ("alpha_limits", "beta_limits"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name} must be (low, high) with low < high, got {(lo, hi)}")
        if self.kind == "mpc-osqp":
            object.__setattr__(self, "solver", "osqp")
        elif self.kind == "mpc-ipopt":
            object.__setattr__(self, "solver", "ipopt")
        return self

    def stage_steps(self) -> np.ndarray:
        """The length of every prediction stage [s], shape (horizon,)."""
        steps = np.full(self.horizon, self.step)
        if self.fine_stages is not None and self.coarse_step is not None:
            steps[min(self.fine_stages, self.horizon) :] = self.coarse_step
        return steps

    @property
    def preview(self) -> float:
        """Length of the horizon [s]."""
        return float(self.stage_steps().sum())

    @property
    def backend(self) -> str:
        """The backend actually used ('osqp' or 'ipopt')."""
        return self.solver
