"""Typed, frozen parameter sets of the model and of Algorithm 1.

Every value is checked on construction, so that bad input fails with a message
naming the parameter *before* any compute (docs/cases.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any


class ParameterError(ValueError):
    """A parameter has an invalid value; the message names it."""


def _check_finite(obj: Any) -> None:
    for f in fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if not math.isfinite(value):
            raise ParameterError(f"{type(obj).__name__}.{f.name} must be finite, got {value!r}")


def _check_nonneg(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value < 0:
            raise ParameterError(f"{name} must be >= 0, got {value!r}")


def _check_pos(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ParameterError(f"{name} must be > 0, got {value!r}")


#: the values of ``Physics.conformation``: B itself, or its square root b (B = b·b)
CONFORMATIONS: tuple[str, ...] = ("B", "sqrt")

#: the values of ``Physics.elastic_stress``: G(φ)B (the paper) or G(φ)(B − I)
ELASTIC_STRESSES: tuple[str, ...] = ("B", "B-I")


@dataclass(frozen=True)
class Physics:
    """Material and model parameters (docs/theory/model.md). Units as the case chooses (the
    paper's Example 2 is CGS: g/cm³, poise, dyne/cm², cm/s²).

    ``trace_term`` switches on the ½ G'(φ) tr B term of (m4) (off by default, as
    in the paper's numerics); ``clip_phi`` evaluates the coefficients at φ clipped
    to [−1, 1] (on by default). Both: docs/theory/departures.md.
    """

    rho_F: float = 1.0
    rho_S: float = 1.0
    mu_F: float = 1.0
    mu_S: float = 1.0
    G_F: float = 0.0
    G_S: float = 1.0
    alpha_F: float = 1.0
    gamma: float = 1e-4
    eps: float = 0.05
    mobility: float = 1.0
    mobility_kind: str = "constant"
    delta_stab: float = 0.0
    body_force: tuple[float, ...] = (0.0, 0.0)
    trace_term: bool = False
    clip_phi: bool = True
    #: the variable of (m5): "B" (the paper's B) or "sqrt" (its symmetric square root
    #: b, B = b·b: positive semidefinite by construction; docs/theory/weak-forms.md)
    conformation: str = "B"
    #: phase fraction in μ, G, α: "linear" (1+φ)/2 (the paper) or "smoothstep"
    #: (2 + 3φ − φ³)/4 (flat at φ = ±1); see MaterialLaws. ρ stays linear.
    fraction: str = "linear"
    #: α(φ): "fraction" (α_F times the fluid fraction above: the paper with "linear") or
    #: "switch" (α_F s(φ), s = 0 for φ ≤ −½ and 1 for φ ≥ ½; see MaterialLaws)
    relaxation: str = "fraction"
    #: the elastic stress of (m1): "B", the paper's G(φ)B, or "B-I", G(φ)(B − I). They differ
    #: by the gradient ∇G(φ), which the pressure absorbs (p − G(φ) is the pressure then): the
    #: same velocity in the continuum, and no spurious force at the interface where B = I
    #: (docs/theory/departures.md, "The elastic stress G(φ)(B − I)")
    elastic_stress: str = "B"

    def __post_init__(self) -> None:
        _check_finite(self)
        if self.fraction not in ("linear", "smoothstep"):
            raise ParameterError(f"fraction must be 'linear' or 'smoothstep', got {self.fraction!r}")
        if self.relaxation not in ("fraction", "switch"):
            raise ParameterError(f"relaxation must be 'fraction' or 'switch', got {self.relaxation!r}")
        if self.trace_term and self.fraction != "linear":
            # MaterialLaws.dG_dphi is the constant G' of the linear law
            raise ParameterError("trace_term (½ G'(φ) tr B) is implemented for fraction = 'linear' only")
        if self.conformation not in CONFORMATIONS:
            raise ParameterError(f"conformation must be 'B' or 'sqrt', got {self.conformation!r}")
        if self.elastic_stress not in ELASTIC_STRESSES:
            raise ParameterError(f"elastic_stress must be 'B' or 'B-I', got {self.elastic_stress!r}")
        _check_pos(self, "rho_F", "rho_S", "eps")
        _check_nonneg(self, "mu_F", "mu_S", "G_F", "G_S", "alpha_F", "gamma", "mobility", "delta_stab")
        if self.mobility_kind not in ("constant", "degenerate"):
            raise ParameterError(
                f"mobility_kind must be 'constant' or 'degenerate', got {self.mobility_kind!r}"
            )
        if not all(math.isfinite(c) for c in self.body_force):
            raise ParameterError(f"body_force must be finite, got {self.body_force!r}")
        # (m5) degenerates where G and α vanish together: G(φ) = α(φ) = 0 at
        # φ = −1 needs G_S > 0, at φ = 1 needs G_F > 0 or α_F > 0. With
        # G_F = G_S = 0 there is no elasticity at all: B ≡ I is not solved for.
        if self.elastic:
            if self.G_S == 0.0:
                raise ParameterError(
                    "G_S must be > 0 when G_F > 0 (with G_S = 0 the B equation (m5) is void "
                    "in the structure); set G_F = G_S = 0 for two-phase flow without elasticity"
                )
            if self.G_F == 0.0 and self.alpha_F == 0.0:
                raise ParameterError(
                    "G_F and alpha_F cannot both be 0 (the B equation (m5) is void in the fluid)"
                )

    @property
    def elastic(self) -> bool:
        """False for two-phase or pure flow (G_F = G_S = 0): the B sub-problem is skipped."""
        return not (self.G_F == 0.0 and self.G_S == 0.0)


@dataclass(frozen=True)
class Discretisation:
    """Polynomial degrees (default: P2–P1 Taylor–Hood, P2 φ and m, P1 B)."""

    degree_v: int = 2
    degree_p: int = 1
    degree_phi: int = 2
    degree_B: int = 1
    #: quadrature degree of the Galerkin terms of (m1)–(m5); 0: UFL's estimate of the
    #: integrand's polynomial degree (exact for polynomial coefficients: 7 for the
    #: P2 momentum operator with P2 ρ(φ), 5 for Cahn–Hilliard and B)
    quadrature_degree: int = 0

    def __post_init__(self) -> None:
        for name in ("degree_v", "degree_p", "degree_phi", "degree_B"):
            if getattr(self, name) < 1:
                raise ParameterError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.quadrature_degree < 0:
            raise ParameterError(
                f"quadrature_degree must be >= 0 (0: estimated), got {self.quadrature_degree!r}"
            )
        if self.degree_v <= self.degree_p:
            raise ParameterError(
                "degree_v must exceed degree_p (an inf-sup stable Taylor–Hood pair), "
                f"got degree_v={self.degree_v}, degree_p={self.degree_p}"
            )


@dataclass(frozen=True)
class Stabilisation:
    """Consistent stabilisation terms (docs/theory/stabilisation.md). Each vanishes on the
    exact solution, so Example 1 keeps its order; all are off (0) by default.

    ``supg_B``: streamline upwinding of the transport of B (m5), test function
    A + τ_B (v_κ·∇)A applied to the strong residual, with
    τ_B = c ((2/(Δt/2))² + (2|v_κ|/h)²)^(−1/2).
    ``supg_ns``: streamline upwinding of the momentum equation (m1), test function
    z + τ_M (v_κ·∇)z on the strong momentum residual, with the standard
    τ_M = c ((2/(Δt/2))² + (2|v_κ|/h)² + 9 (4ν/h²)²)^(−1/2), ν = μ(φ)/ρ(φ). No PSPG
    (it spoils the weak divergence constraint of Taylor–Hood).
    ``grad_div``: C ρ(φ) h |v_κ| (∇·v, ∇·z), which penalises the divergence
    defect of the Taylor–Hood velocity.
    ``supg_phi``: streamline upwinding of the φ transport (m3), test function
    κ + τ_φ (v_κ·∇)κ on the strong residual, τ_φ = c ((2/(Δt/2))² + (2|v_κ|/h)²)^(−1/2)
    (mass-conservative: a constant κ does not see it).
    h is the cell diameter. The terms are integrated with ``quadrature_degree``
    (0: 2·degree_v for Navier–Stokes, degree_B + degree_v for B); their
    coefficients are not polynomials and UFL's degree estimate makes assembly
    about ten times dearer.
    ``B_extrapolation``: how B^{n+1} follows from the converged half step (ex2).
    "linear" is the paper's 2B^{n+1/2} − Bⁿ, i.e. Crank–Nicolson for B. Its
    amplification of the relaxation α(φ)(B − I) is (1 − z)/(1 + z) with
    z = α(φ)(Δt/2)/G(φ), which tends to −1 where G(φ) → 0: on the fluid side of the
    interface (G_F = 0) any B − I flips sign every step without decaying, B loses
    positive definiteness, and G(φ)(B − I) in the interface tail drives spurious
    velocities (a mechanism of the Example 2 Case 1 breakdown before contact with
    the paper's laws; docs/theory/departures.md, "Example 2: departures for the
    stiff ball"). "damped" uses
    B^{n+1} = B^{n+1/2} + w (B^{n+1/2} − Bⁿ), w = (1 + z)/(1 + z + z²), nodally:
    amplification 1/((1 + z)(1 + z + z²)) ∈ (0, 1], = e^{−2z} + O(z³) (second
    order), L-stable (→ 0 in the fluid), w = 1 where α = 0 (the solid: unchanged).
    """

    supg_B: float = 0.0
    supg_phi: float = 0.0
    supg_ns: float = 0.0
    grad_div: float = 0.0
    quadrature_degree: int = 0
    B_extrapolation: str = "linear"

    def __post_init__(self) -> None:
        if self.B_extrapolation not in ("linear", "damped"):
            raise ParameterError(f"B_extrapolation must be 'linear' or 'damped', got {self.B_extrapolation!r}")
        _check_finite(self)
        _check_nonneg(self, "supg_B", "supg_phi", "supg_ns", "grad_div", "quadrature_degree")

    @property
    def active(self) -> bool:
        return (
            self.supg_B > 0 or self.supg_phi > 0 or self.supg_ns > 0 or self.grad_div > 0
        )


#: the sub-problems of a sweep, in order (the names of their solvers and PETSc options)
SUBPROBLEMS: tuple[str, ...] = ("cahn_hilliard", "elastic_tensor", "navier_stokes")


@dataclass(frozen=True)
class SubIterationControl:
    """The stopping rule of the sub-iteration loop (docs/theory/scheme.md, "Stopping rule").

    The loop stops when the relative L² increments of v, φ and B all fall below
    ``tol``. It *stalls* when the increments stop decreasing at a level no larger
    than ``stall_tol`` for ``stall_window`` sweeps (round-off floor); a stall is
    accepted (and reported) when ``accept_stall``. It *diverges* when an increment
    exceeds ``divergence_limit`` or is not finite. After ``max_iter`` sweeps
    without convergence the step fails (or is cut, with ``cut_steps``).
    """

    tol: float = 1e-8
    max_iter: int = 50
    stall_tol: float = 1e-6
    stall_window: int = 6
    accept_stall: bool = True
    divergence_limit: float = 1e3
    cut_steps: bool = False
    max_cuts: int = 6
    #: absolute floor of the norm in ‖Δz‖ / max(‖z‖, floor): a field at rest
    #: (round-off values) does not read as an O(1) relative change. In the field's
    #: units times sqrt(volume).
    increment_floor: float = 1e-8
    #: "none" (plain fixed point), "aitken" (dynamic relaxation of the sweep,
    #: Irons–Tuck form of Aitken's Δ² on the scaled residual of v, φ, m and B) or
    #: "anderson" (type-II Anderson mixing of the same scaled vectors)
    acceleration: str = "none"
    #: Anderson: the number of previous sweeps whose differences are mixed
    anderson_depth: int = 5
    #: relaxation factor of the first sweep with Aitken (1: the plain sweep)
    omega0: float = 1.0
    #: bounds of the Aitken factor
    omega_min: float = 0.05
    omega_max: float = 1.5
    #: step controller after a cut: 0 returns to the nominal Δt at the next step;
    #: K > 0 keeps the cut Δt and doubles it after K consecutive steps that
    #: converge in at most ``grow_iterations`` sweeps (never beyond the nominal Δt)
    grow_after: int = 0
    grow_iterations: int = 8
    #: back-off of the growth: a doubled Δt whose first step is cut doubles the
    #: easy steps the next growth waits for, up to ``grow_after · 2**grow_backoff``;
    #: a doubled Δt whose first step passes resets it (0: always ``grow_after``)
    grow_backoff: int = 4
    #: "current": every sweep assembles and factorises each sub-problem's operator
    #: with the latest iterate (the paper's Algorithm 1). "frozen": the operators are
    #: assembled and factorised at the first sweep of a step and reused; the later
    #: sweeps are defect corrections z ← z + A₀⁻¹ (b − A z) with the residual of the
    #: current forms (:class:`~diffuse_fsi.linalg.LinearSolver`). Same fixed point, far
    #: cheaper sweeps.
    operators: str = "current"
    #: with frozen operators: re-factorise when a sweep reduces the largest
    #: increment by less than this factor (0: never within a step)
    refresh_ratio: float = 0.7
    #: with frozen operators: after this many consecutive steps on exact sweeps
    #: (frozen sweeps failed and were retried), start the next ``exact_hold`` steps
    #: with exact sweeps, then try frozen ones again (0: always try them first); a
    #: step converging on frozen sweeps ends the streak only if it took at most
    #: ``grow_iterations`` sweeps
    exact_after: int = 2
    exact_hold: int = 10
    #: the sub-problems that exact sweeps (the retry of a failed frozen step, the held
    #: steps) re-factorise at every sweep; the others keep the step's frozen factors
    exact_subproblems: tuple[str, ...] = SUBPROBLEMS

    def __post_init__(self) -> None:
        _check_finite(self)
        if self.operators not in ("current", "frozen"):
            raise ParameterError(f"operators must be 'current' or 'frozen', got {self.operators!r}")
        if not 0.0 <= self.refresh_ratio < 1.0:
            raise ParameterError(f"refresh_ratio must be in [0, 1), got {self.refresh_ratio!r}")
        if self.acceleration not in ("none", "aitken", "anderson"):
            raise ParameterError(
                f"acceleration must be 'none', 'aitken' or 'anderson', got {self.acceleration!r}"
            )
        if self.anderson_depth < 1:
            raise ParameterError(f"anderson_depth must be >= 1, got {self.anderson_depth!r}")
        if not 0 < self.omega_min <= self.omega0 <= self.omega_max:
            raise ParameterError(
                "0 < omega_min <= omega0 <= omega_max expected, got "
                f"{self.omega_min!r}, {self.omega0!r}, {self.omega_max!r}"
            )
        _check_pos(self, "tol", "divergence_limit")
        _check_nonneg(self, "stall_tol", "increment_floor")
        if self.max_cuts < 0:
            raise ParameterError(f"max_cuts must be >= 0, got {self.max_cuts!r}")
        if self.max_iter < 1:
            raise ParameterError(f"max_iter must be >= 1, got {self.max_iter!r}")
        if self.grow_after < 0 or self.grow_iterations < 1:
            raise ParameterError(
                f"grow_after must be >= 0 and grow_iterations >= 1, got {self.grow_after!r}, {self.grow_iterations!r}"
            )
        if self.grow_backoff < 0:
            raise ParameterError(f"grow_backoff must be >= 0, got {self.grow_backoff!r}")
        if self.exact_after < 0 or self.exact_hold < 1:
            raise ParameterError(
                f"exact_after must be >= 0 and exact_hold >= 1, got {self.exact_after!r}, {self.exact_hold!r}"
            )
        if not self.exact_subproblems or not set(self.exact_subproblems) <= set(SUBPROBLEMS):
            raise ParameterError(
                f"exact_subproblems must be a non-empty list of {', '.join(map(repr, SUBPROBLEMS))}, "
                f"got {list(self.exact_subproblems)!r}"
            )
        if self.stall_window < 2:
            raise ParameterError(f"stall_window must be >= 2, got {self.stall_window!r}")


@dataclass(frozen=True)
class SolverOptions:
    """PETSc options per linear solve (the case's ``[solvers.*]`` tables): the three
    sub-problems (merged over the MUMPS defaults) and the ρ-weighted projection of the
    extrapolated velocity (CG with Jacobi by default)."""

    cahn_hilliard: dict[str, Any] = field(default_factory=dict)
    elastic_tensor: dict[str, Any] = field(default_factory=dict)
    navier_stokes: dict[str, Any] = field(default_factory=dict)
    projection: dict[str, Any] = field(
        default_factory=lambda: {"ksp_type": "cg", "pc_type": "jacobi", "ksp_rtol": 1e-13, "ksp_atol": 1e-30}
    )
