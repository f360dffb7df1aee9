"""PETSc options in a case are data, not code: the allow-list of ``solvers.<table>``.

Only option names on the allow-list (:func:`petsc_option_allowed`: KSP settings,
``pc_type`` and the families of the supported preconditioners, MUMPS controls,
each also under sub-solver prefixes) and plain values pass
(:func:`check_solver_options`); options that view, monitor, log or write files,
read option files or load code are refused. This module imports nothing from
diffuse_fsi: the checks raise :class:`SolverOptionError` or the error class the
caller passes (:mod:`diffuse_fsi.config` passes its ``ConfigError``).
"""

from __future__ import annotations

import re
from typing import Any


class SolverOptionError(ValueError):
    """A refused PETSc option of a case; the message names the key."""


#: prefixes of sub-solvers, stripped (any number of times) before the option is checked
_SUBSOLVER_PREFIX = re.compile(r"fieldsplit_[A-Za-z0-9]+_|sub_|mg_levels_(?:[0-9]+_)?|mg_coarse_")
#: the KSP options accepted (Krylov method, tolerances, restarts, sides, norms)
KSP_OPTIONS: frozenset[str] = frozenset({
    "ksp_type", "ksp_rtol", "ksp_atol", "ksp_divtol", "ksp_max_it", "ksp_min_it",
    "ksp_gmres_restart", "ksp_gmres_modifiedgramschmidt", "ksp_gmres_classicalgramschmidt",
    "ksp_gmres_cgs_refinement_type", "ksp_gmres_preallocate", "ksp_norm_type", "ksp_pc_side",
    "ksp_initial_guess_nonzero", "ksp_reuse_preconditioner", "ksp_error_if_not_converged",
    "ksp_converged_use_initial_residual_norm", "ksp_richardson_scale", "ksp_chebyshev_eigenvalues",
    "ksp_chebyshev_esteig", "ksp_chebyshev_esteig_steps", "ksp_lgmres_augment", "ksp_bcgsl_ell",
    "ksp_diagonal_scale", "ksp_diagonal_scale_fix", "ksp_knoll",
})  # fmt: skip
#: the PC options accepted: the type, and the families of these preconditioners
PC_OPTIONS: frozenset[str] = frozenset({"pc_type", "pc_use_amat"})
PC_FAMILIES: tuple[str, ...] = (
    "pc_factor_", "pc_fieldsplit_", "pc_gamg_", "pc_mg_", "pc_asm_", "pc_gasm_", "pc_bjacobi_", "pc_jacobi_",
    "pc_sor_",
)  # fmt: skip
#: MUMPS controls ICNTL(N) / CNTL(N); ICNTL(1-3) are output units, ICNTL(22) out-of-core files
_MUMPS = re.compile(r"mat_mumps_(icntl|cntl)_([0-9]+)")
_MUMPS_ICNTL = frozenset(range(4, 61)) - {22}
_MUMPS_CNTL = frozenset(range(1, 16))
#: refused anywhere in a key, even under an allowed family: options that view, print,
#: log or write files, read option files, or load code (python types)
REFUSED_WORDS: tuple[str, ...] = (
    "view", "monitor", "log", "options_file", "file", "draw", "history", "python", "_test", "dump",
    "matlab", "binary", "info", "save",
)  # fmt: skip
#: the project's own keys per table (not PETSc options; consumed before PETSc sees the table)
OWN_OPTIONS: dict[str, dict[str, type]] = {"cahn_hilliard": {"swap_rows": bool}}
_OPTION_KEY = re.compile(r"[A-Za-z0-9_]+")
_OPTION_VALUE = re.compile(r"[A-Za-z0-9_.+-]*")
_ALLOWED_OPTIONS = (
    "allowed: KSP settings (ksp_type, ksp_rtol, ksp_atol, ksp_max_it, ksp_gmres_restart, ...; "
    "docs/cases.md, Solver options), pc_type and pc_factor_/fieldsplit_/gamg_/mg_/asm_/gasm_/bjacobi_/"
    "jacobi_/sor_*, mat_mumps_icntl_N and mat_mumps_cntl_N, each also under the prefixes "
    "fieldsplit_<split>_, sub_, mg_levels_, mg_coarse_"
)


def petsc_option_allowed(name: str) -> bool:
    """Whether the PETSc option ``name`` (without the leading ``-``) is on the allow-list."""
    if not _OPTION_KEY.fullmatch(name) or any(word in name for word in REFUSED_WORDS):
        return False
    rest = name
    while m := _SUBSOLVER_PREFIX.match(rest):
        rest = rest[m.end():]
    if rest in KSP_OPTIONS or rest in PC_OPTIONS:
        return True
    if any(rest.startswith(family) and len(rest) > len(family) for family in PC_FAMILIES):
        return True
    mumps = _MUMPS.fullmatch(rest)
    if mumps:
        return int(mumps.group(2)) in (_MUMPS_ICNTL if mumps.group(1) == "icntl" else _MUMPS_CNTL)
    return False


def check_solver_options(
    table: str, options: dict[str, Any], error: type[Exception] = SolverOptionError
) -> None:
    """The PETSc options of ``solvers.<table>``: every key on the allow-list
    (:func:`petsc_option_allowed`), every value a boolean, number or plain word;
    a refused one raises ``error`` (a message naming the key)."""
    own = OWN_OPTIONS.get(table, {})
    for name, value in options.items():
        key = f"solvers.{table}.{name}"
        if name in own:
            if not isinstance(value, own[name]):
                raise error(f"{key}: expected {own[name].__name__}, got {value!r}")
            continue
        if name.startswith("-"):
            raise error(f"{key}: write PETSc option names without the leading '-'")
        others = [t for t, keys in OWN_OPTIONS.items() if name in keys]
        if others:
            raise error(f"{key}: applies to solvers.{others[0]} only")
        if not petsc_option_allowed(name):
            raise error(
                f"{key}: not an allowed PETSc option (options that view, monitor, log or write files, "
                f"read option files or load code, and unknown options are refused; {_ALLOWED_OPTIONS})"
            )
        if not isinstance(value, (bool, int, float, str)):
            raise error(f"{key}: expected a string, number or boolean, got {value!r}")
        if isinstance(value, str) and (not _OPTION_VALUE.fullmatch(value) or "python" in value.lower()):
            raise error(
                f"{key}: {value!r} is not an allowed option value (letters, digits and _ . + - only; "
                "no paths, viewers or python types)"
            )
