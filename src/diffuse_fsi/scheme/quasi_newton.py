"""Interface quasi-Newton with reuse (IQN-ILS) on distributed vectors.

:class:`IQNILS` is the coupling acceleration ``acceleration = "iqn-ils"``: the
quasi-Newton update of Anderson mixing (type II; IQN-ILS of Degroote, Bruggeman,
Haelterman & Vierendeels 2009, Computers & Structures 87:793), whose secant columns
outlive one attempt at a step. With x_κ = z_κ, x̃_κ = z̃_{κ+1} (the sweep's output) and
r_κ = x̃_κ − x_κ in the problem's scaled coordinates, the columns are
V = [r_{j+1} − r_j] and W = [x̃_{j+1} − x̃_j]; the update is

    α = argmin ‖V α + r_κ‖,    z_{κ+1} = x̃_κ + W α,

which is Anderson's z_{κ+1} = g − ΔG γ with γ = −α. The columns of the current attempt
come first, newest first, then those of the last ``reuse_steps`` accepted steps (newest
step first), so that the first sweep of a step already takes a quasi-Newton update.

The least-squares problem is solved by a QR factorisation V = Q R kept up to date as
columns come and go (:class:`SecantQR`): a new column is orthogonalised against Q by
modified Gram–Schmidt with one re-orthogonalisation pass, all on the problem's global
inner product (each rank holds its local rows of V, W, Q and the same small R), and
moved to the front with Givens rotations; a column is deleted with Givens rotations.
Nothing is gathered to one rank.

Filter: QR2 (Haelterman, Bogaers, Scheufele, Uekermann & Mehl 2016, Computers &
Structures 171:9; preCICE's ``QR2``): in the newest-first order a column is dropped
when the part of it orthogonal to the newer kept columns is below ``filter_tol`` times
its norm, |R_jj| < ε_f ‖V_j‖ — the newest column is never dropped. QR1 (|R_jj| <
ε_f ‖R‖_F) is not used: ‖R‖_F is set by the largest columns, the first differences of
a step, while the differences near convergence are orders of magnitude smaller, so QR1
would drop precisely the newest, most relevant columns; QR2 is invariant to each
column's scale. preCICE rebuilds the QR2 factorisation en bloc at every iteration;
here the same kept set (in exact arithmetic) follows from the updated R, at O(m n)
per sweep instead of O(m² n), and the factorisation is rebuilt en bloc only when a
new column is itself nearly dependent on the older ones.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

Inner = Callable[[Any, Any], float]


def _back_substitute(R: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with R x = b for upper triangular R (non-zero diagonal)."""
    m = b.size
    x = np.zeros(m)
    for i in range(m - 1, -1, -1):
        x[i] = (b[i] - R[i, i + 1 :] @ x[i + 1 :]) / R[i, i]
    return x


def _givens(a: float, b: float) -> tuple[float, float]:
    """(c, s) with [[c, s], [−s, c]] (a, b) = (hypot(a, b), 0)."""
    r = math.hypot(a, b)
    if r == 0.0:
        return 1.0, 0.0
    return a / r, b / r


class SecantQR:
    """The QR factorisation V = Q R of the secant columns, newest first, with the
    paired W columns and an owner tag per column, filtered by QR2.

    Each rank holds the local rows of the columns of V, W and Q (arrays) and the same
    m × m upper triangular R: every number R holds is made of global inner products,
    so every decision (which column to drop) is the same on every rank.
    """

    def __init__(self, inner: Inner, filter_tol: float) -> None:
        self.inner = inner
        self.filter_tol = filter_tol
        self.V: list[Any] = []
        self.W: list[Any] = []
        self.Q: list[Any] = []
        self.owner: list[int] = []  # 0: the current attempt; k ≥ 1: the k-th last accepted step
        self.R = np.zeros((0, 0))
        self.filtered = 0  # columns dropped by the filter (or exactly dependent), in all
        self.rebuilds = 0  # en-bloc factorisations

    def __len__(self) -> int:
        return len(self.V)

    def clear(self) -> None:
        self.V, self.W, self.Q, self.owner = [], [], [], []
        self.R = np.zeros((0, 0))

    # --- Gram–Schmidt -----------------------------------------------------------
    def _orthogonalise(self, v: Any, Q: list[Any]) -> tuple[Any, np.ndarray, float, float]:
        """(u, s, ρ, ‖v‖): u = v − Q s ⟂ Q by modified Gram–Schmidt with one
        re-orthogonalisation pass, ρ = ‖u‖ (global inner products)."""
        norm = math.sqrt(max(self.inner(v, v), 0.0))
        u = v.copy()
        s = np.zeros(len(Q))
        for _ in range(2):  # "twice is enough" (Giraud, Langou & Rozložník 2005)
            for j, q in enumerate(Q):
                c = self.inner(q, u)
                u -= c * q
                s[j] += c
        return u, s, math.sqrt(max(self.inner(u, u), 0.0)), norm

    def _kept(self, rho: float, norm: float) -> bool:
        """The QR2 test: the orthogonal part ρ of a column of norm ‖v‖ is kept."""
        return rho > self.filter_tol * norm and rho > 0.0 and math.isfinite(rho)

    def rebuild(self) -> None:
        """Factorise the columns en bloc, newest first, dropping each column that fails
        the QR2 test against the kept newer ones (preCICE's QR2)."""
        self.rebuilds += 1
        V, W, owner = self.V, self.W, self.owner
        self.clear()
        diag: list[float] = []
        cols: list[np.ndarray] = []
        for v, w, o in zip(V, W, owner, strict=True):
            u, s, rho, norm = self._orthogonalise(v, self.Q)
            if not self._kept(rho, norm):
                self.filtered += 1
                continue
            self.Q.append(u / rho)
            self.V.append(v)
            self.W.append(w)
            self.owner.append(o)
            cols.append(s)
            diag.append(rho)
        m = len(self.V)
        self.R = np.zeros((m, m))
        for j in range(m):
            self.R[:j, j] = cols[j]
            self.R[j, j] = diag[j]

    # --- updates ----------------------------------------------------------------
    def insert_front(self, v: Any, w: Any, owner: int = 0) -> None:
        """Add the newest column pair (v, w) in front, then filter the older columns."""
        m = len(self.V)
        u, s, rho, norm = self._orthogonalise(v, self.Q)
        if norm == 0.0 or not math.isfinite(norm):
            self.filtered += 1
            return
        if not self._kept(rho, norm):
            # v (nearly) in the span of the older columns: the factorisation in the
            # newest-first order drops older columns instead; built en bloc
            self.V.insert(0, v)
            self.W.insert(0, w)
            self.owner.insert(0, owner)
            self.rebuild()
            return
        # append (v as the last column), then rotate it to the front
        R = np.zeros((m + 1, m + 1))
        R[:m, 1:] = self.R
        R[:m, 0] = s
        R[m, 0] = rho
        Q = [*self.Q, u / rho]
        for l in range(m - 1, -1, -1):  # zero R[l+1, 0] against R[l, 0]
            c, sn = _givens(R[l, 0], R[l + 1, 0])
            R[l : l + 2, :] = np.array([[c, sn], [-sn, c]]) @ R[l : l + 2, :]
            R[l + 1, 0] = 0.0
            Q[l], Q[l + 1] = c * Q[l] + sn * Q[l + 1], c * Q[l + 1] - sn * Q[l]
        self.R, self.Q = R, Q
        self.V.insert(0, v)
        self.W.insert(0, w)
        self.owner.insert(0, owner)
        self.apply_filter(start=1)

    def delete(self, k: int) -> None:
        """Remove column k (Givens rotations restore the triangular R)."""
        m = len(self.V)
        R = np.delete(self.R, k, axis=1)
        Q = self.Q
        for l in range(k, m - 1):  # zero the subdiagonal R[l+1, l]
            c, sn = _givens(R[l, l], R[l + 1, l])
            R[l : l + 2, l:] = np.array([[c, sn], [-sn, c]]) @ R[l : l + 2, l:]
            R[l + 1, l] = 0.0
            Q[l], Q[l + 1] = c * Q[l] + sn * Q[l + 1], c * Q[l + 1] - sn * Q[l]
        self.R = R[: m - 1, :]
        self.Q = Q[: m - 1]
        del self.V[k], self.W[k], self.owner[k]

    def truncate(self, m: int) -> None:
        """Keep the first (newest) m columns: the leading part of the factorisation."""
        self.R = self.R[:m, :m].copy()
        del self.Q[m:], self.V[m:], self.W[m:], self.owner[m:]

    def apply_filter(self, start: int = 0) -> None:
        """Drop, front to back from ``start``, each column with |R_jj| below
        ``filter_tol`` times its norm ‖R_{:,j}‖ = ‖V_j‖ (QR2 on the current order)."""
        j = start
        while j < len(self.V):
            if self._kept(abs(self.R[j, j]), float(np.linalg.norm(self.R[: j + 1, j]))):
                j += 1
            else:
                self.delete(j)
                self.filtered += 1

    # --- the least-squares problem ------------------------------------------------
    def coefficients(self, r: Any) -> np.ndarray:
        """α = argmin ‖V α + r‖ = −R⁻¹ Qᵀ r."""
        b = np.array([self.inner(q, r) for q in self.Q])
        return -_back_substitute(self.R, b)


class IQNILS:
    """IQN-ILS with the columns of the last ``reuse_steps`` accepted steps, QR2-filtered.

    The state outlives one :func:`~diffuse_fsi.scheme.subiteration.fixed_point` call:
    :func:`~diffuse_fsi.scheme.time_steps` keeps one (or takes the driver's) and each
    attempt calls :meth:`begin`, :meth:`update` per accelerated sweep, then
    :meth:`accept` (the attempt was accepted: its columns, the deciding sweep's
    included, join the history; the oldest step beyond ``reuse_steps`` leaves it) or
    :meth:`reject` (it failed). Per attempt at most ``depth`` columns of its own are
    kept (the oldest dropped first), so each reused step adds at most ``depth``.

    Resets: :meth:`forget` drops every column (the driver calls it after each
    checkpoint: a restart starts with no history, so the run that goes on must too);
    :meth:`reject` does as well — a failed attempt's columns are not reused, and its
    retry (exact sweeps, or Δt/2) is another sweep map than the one the older columns
    describe; :meth:`use_for` does when the kind of sweep changes (frozen or exact);
    :meth:`update` does when the vectors' size changes on any rank (a new mesh).

    Safeguards. Restart (as :class:`~diffuse_fsi.scheme.subiteration.Anderson`'s): a
    sweep whose residual is more than ``RESTART_GROWTH`` = 4 times the previous sweep's
    clears the current and the reused columns and takes the plain sweep, at most once
    per attempt (kept for the two-cycle Anderson's restart was measured on; on the quick
    Case 1 it never triggers). Stale columns: a sweep after an update that used reused
    columns and that reduces the residual by less than ``STALE_RATIO`` = ½ drops the
    reused columns (the attempt's own stay): the map they describe is no longer the
    step's. Measured on the quick Case 1 from its Anderson state at t = 0.036, through
    contact (37 steps): 11.1 sweeps per step with Anderson, 12.6 with 4 reused steps,
    11.5 with this rule; in the fall (t = 0.015–0.027, 40 steps) it never acts (6.03
    with Anderson, 5.97 with reuse, with or without it).

    With ``reuse_steps = 0`` and no column filtered the iterates are Anderson's (the
    least-squares problem solved by QR instead of regularised normal equations).
    """

    RESTART_GROWTH = 4.0
    STALE_RATIO = 0.5

    def __init__(self, reuse_steps: int, depth: int, filter_tol: float, *, restart: bool = True) -> None:
        self.reuse_steps = reuse_steps
        self.depth = depth
        self.filter_tol = filter_tol
        self.restart = restart
        self.qr: SecantQR | None = None
        self.kind: str | None = None
        self.restarts = 0  # in the current attempt
        self.stats = {"restarts": 0, "stale": 0, "forgets": 0, "first_sweep_updates": 0, "rejects": 0}
        self._begin_attempt()

    @classmethod
    def for_control(cls, control: Any) -> IQNILS | None:
        """The accelerator of a ``SubIterationControl`` (None unless ``acceleration = "iqn-ils"``)."""
        if control.acceleration != "iqn-ils":
            return None
        return cls(control.reuse_steps, control.anderson_depth, control.filter_tol)

    # --- the history ------------------------------------------------------------
    @property
    def columns(self) -> int:
        """The columns held (current attempt and reused steps)."""
        return 0 if self.qr is None else len(self.qr)

    @property
    def reused(self) -> int:
        """The columns of previous accepted steps."""
        return 0 if self.qr is None else sum(o > 0 for o in self.qr.owner)

    def forget(self) -> None:
        """Drop every column (current and reused)."""
        if self.qr is not None:
            if len(self.qr):
                self.stats["forgets"] += 1
            self.qr.clear()
        self._begin_attempt()

    def use_for(self, kind: str) -> None:
        """The next attempts sweep with ``kind`` ("frozen" or "exact"): columns of the
        other kind describe another map and are dropped."""
        if kind != self.kind:
            self.forget()
            self.kind = kind

    def _begin_attempt(self) -> None:
        self.f_prev: Any = None
        self.g_prev: Any = None
        self._f_prev_sq = 0.0
        self._first = True
        self.restarts = 0

    def begin(self, inner: Inner) -> None:
        """Start an attempt on a problem whose global inner product is ``inner``."""
        if self.qr is None:
            self.qr = SecantQR(inner, self.filter_tol)
        self.qr.inner = inner
        if any(o == 0 for o in self.qr.owner):  # an attempt that ended without accept/reject
            self.forget()
        self._begin_attempt()

    def _check_size(self, x: Any) -> None:
        """Forget the history when the local size of the vectors changed on any rank
        (collective: each rank adds its mismatch through the global inner product of
        one-element vectors)."""
        qr = self.qr
        assert qr is not None
        if not len(qr):
            return
        mismatch = np.array([0.0 if np.shape(qr.V[0]) == np.shape(x) else 1.0])
        if qr.inner(mismatch, np.ones(1)) > 0.0:
            self.forget()

    def _add(self, f: Any, g: Any) -> None:
        """The column pair (f − f_prev, g − g_prev) of the current attempt, depth-capped."""
        qr = self.qr
        assert qr is not None
        qr.insert_front(f - self.f_prev, g - self.g_prev, owner=0)
        own = [j for j, o in enumerate(qr.owner) if o == 0]
        while len(own) > self.depth:
            qr.delete(own.pop())

    def update(self, x: Any, g: Any) -> Any:
        """The next iterate from the sweep's input x and output g (local parts)."""
        qr = self.qr
        assert qr is not None, "begin() first"
        if self._first:
            self._check_size(x)
        f = g - x
        f_sq = qr.inner(f, f)
        jump = self.f_prev is not None and f_sq > self.RESTART_GROWTH**2 * self._f_prev_sq
        if self.restart and not self.restarts and jump:
            qr.clear()
            self.f_prev = None
            self.restarts += 1
            self.stats["restarts"] += 1
        slow = f_sq > self.STALE_RATIO**2 * self._f_prev_sq
        stale = self.STALE_RATIO > 0 and self.f_prev is not None and slow
        if stale and self.reused:
            qr.truncate(len(qr) - self.reused)  # the reused columns are at the back
            self.stats["stale"] += 1
        if self.f_prev is not None:
            self._add(f, g)
        self.f_prev, self.g_prev, self._f_prev_sq = f, g, f_sq
        if self._first and len(qr):
            self.stats["first_sweep_updates"] += 1
        self._first = False
        if not len(qr):
            return g
        alpha = qr.coefficients(f)
        out = g.copy()
        for a, w in zip(alpha, qr.W, strict=True):
            out += a * w
        return out

    def accept(self, x: Any = None, g: Any = None) -> None:
        """The attempt was accepted; (x, g) is the deciding sweep's pair (its column is
        kept too). The attempt's columns become the newest reused step."""
        qr = self.qr
        if qr is None:
            return
        if x is not None and self.f_prev is not None:
            self._add(g - x, g)
        qr.owner = [o + 1 for o in qr.owner]
        keep = sum(o <= self.reuse_steps for o in qr.owner)  # the older steps are at the back
        qr.truncate(keep)
        self._begin_attempt()

    def reject(self) -> None:
        """The attempt failed: its columns, and the reused ones, are dropped."""
        self.stats["rejects"] += 1
        self.forget()
