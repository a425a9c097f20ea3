"""Explicit Runge-Kutta steppers: a Butcher tableau plus one step function.

The steppers share the interface of :class:`scipy.integrate.OdeSolver`
(``t``, ``y``, ``t_old``, ``step()``, ``dense_output()``), so one driver
(:func:`formsim.integrate.solve`) runs them and scipy's own solvers alike.
They know nothing about agents: they integrate ``dy/dt = fun(t, y)`` for a
flat state vector ``y``.
"""

from __future__ import annotations

import math

import numpy as np

from .outcomes import Outcome

__all__ = [
    "RungeKutta",
    "RK4",
    "DormandPrince",
    "PolyDense",
    "HermiteDense",
    "StepFailed",
    "LAST_STEP_SLACK",
    "fixed_step_end",
    "fixed_step_count",
    "step_floor",
]

SAFETY, MIN_FACTOR, MAX_FACTOR = 0.9, 0.2, 10.0

#: Fixed-step grid slack, in units of ``dt``: a step that would end within
#: ``LAST_STEP_SLACK * dt`` of the bound ends on the bound (no sliver of a last step).
LAST_STEP_SLACK = 1e-9


def fixed_step_end(t0: float, k: int, dt: float, t_bound: float) -> float:
    """End of the ``k``-th fixed step from ``t0``: ``t0 + k dt``, or ``t_bound`` beyond it
    or within ``LAST_STEP_SLACK * dt`` of it.

    Step ends are ``t0 + k dt``, not accumulated sums, so they land on the output grid
    (:func:`formsim.integrate.output_grid`). The compiled backend applies the same rule with
    the same :data:`LAST_STEP_SLACK`.
    """
    t_new = min(t0 + k * dt, t_bound)
    if t_bound - t_new < LAST_STEP_SLACK * dt:
        t_new = t_bound
    return t_new


def step_floor(t: float, t_bound: float) -> float:
    """The smallest trial step an adaptive stepper takes at ``t`` before it gives up (s).

    ``10 spacing(max(|t|, |t_bound|))``: scipy's "required step size is less than spacing
    between numbers", measured at the run's largest time instead of at ``t``, so the
    floor does not depend on where the time axis starts. A step below it cannot move
    ``t`` by a representable amount once ``t`` nears the end, and near ``t = 0`` scipy's
    own floor (``10 spacing(t)``) lets a run creep on at steps of 1e-33 s (an agent
    started 1e-15 of a radius off an obstacle's surface does). The compiled backend
    applies the same rule.
    """
    tm = max(abs(t), abs(t_bound))
    return float(10 * (np.nextafter(tm, np.inf) - tm))


def fixed_step_count(span: float, dt: float) -> int:
    """Number of fixed steps of size ``dt`` that cover ``span``: the last one may be short,
    but not shorter than ``LAST_STEP_SLACK * dt`` (it is dropped then)."""
    k = int(math.floor(span / dt + LAST_STEP_SLACK))
    if span - k * dt > LAST_STEP_SLACK * dt:
        k += 1
    return k


class StepFailed(RuntimeError):
    """The stepper cannot continue (step size underflow or a non-finite fixed step).

    ``collapse`` is True for a step-size collapse (the state has not changed). For a
    failed fixed step, ``states`` lists the finite ``(t, y)`` the step passed
    through (its stage states in time order, then its end state if finite), so the
    driver can still check events on the step: a stage that lands exactly on a
    singularity (an obstacle surface, say) is a contact, not a divergence.
    """

    def __init__(self, message: str, states=(), *, collapse: bool = False):
        super().__init__(message)
        self.states = list(states)
        self.collapse = collapse


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x)))


class RungeKutta:
    """Base explicit RK stepper. Subclasses set the tableau as class attributes.

    Attributes
    ----------
    A, B, C : ndarray
        Butcher tableau: ``k_s = f(t + C_s h, y + h Σ A_sj k_j)``, ``y+ = y + h Σ B_s k_s``.
    E : ndarray or None
        Error weights over ``(k_1, ..., k_s, f(y+))``; ``None`` for fixed-step only.
    order : int
        Order of the propagated solution.
    error_order : int
        Order of the embedded error estimator.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    E: np.ndarray | None = None
    order: int
    error_order: int = 0
    n_stages: int

    def __init__(
        self,
        fun,
        t0: float,
        y0: np.ndarray,
        t_bound: float,
        *,
        rtol: float = 1e-6,
        atol: float = 1e-8,
        dt: float | None = None,
        adaptive: bool | None = None,
        max_step: float = np.inf,
    ):
        self.fun = fun
        self.t = float(t0)
        self.y = np.array(y0, dtype=float)
        self.t_bound = float(t_bound)
        self.rtol, self.atol = rtol, atol
        self.adaptive = (self.E is not None) if adaptive is None else adaptive
        if self.adaptive and self.E is None:
            raise ValueError(f"{type(self).__name__} has no error estimator; give dt")
        if not self.adaptive and dt is None:
            raise ValueError("a fixed-step run needs dt")
        self.max_step = max_step
        self.nfev = 1
        self.f = np.asarray(fun(self.t, self.y), dtype=float)
        self.t_old = self.y_old = self.f_old = None
        self.K = np.empty((self.n_stages + 1, self.y.size))
        self.nsteps = self.nrejected = self._k_fixed = 0
        self.dt = dt
        self._t0 = self.t
        if self.adaptive:
            # The first step is the stepper's own estimate, never ``dt``: an adaptive run's
            # steps (and the continuous-time minima taken on them) must not depend on the
            # output interval (issue 13). ``max_step`` caps it in the step loop.
            self.h = self._initial_step()

    # -- one step ----------------------------------------------------------
    def _rk_step(self, t: float, y: np.ndarray, f: np.ndarray, h: float):
        """Fill ``self.K`` and return ``(y_new, f_new)``."""
        K = self.K
        K[0] = f
        self._stages = []
        for s in range(1, self.n_stages):
            ys = y + h * (self.A[s, :s] @ K[:s])
            self._stages.append((t + self.C[s] * h, ys))
            K[s] = self.fun(t + self.C[s] * h, ys)
        y_new = y + h * (self.B @ K[: self.n_stages])
        f_new = np.asarray(self.fun(t + h, y_new), dtype=float)
        K[-1] = f_new
        self.nfev += self.n_stages
        return y_new, f_new

    def step(self) -> None:
        """Advance by one accepted step; raise :class:`StepFailed` if impossible."""
        if self.adaptive:
            self._step_adaptive()
        else:
            self._step_fixed()
        self.nsteps += 1

    def _step_fixed(self) -> None:
        self._k_fixed += 1
        t_new = fixed_step_end(self._t0, self._k_fixed, self.dt, self.t_bound)
        h = t_new - self.t
        with np.errstate(all="ignore"):
            y_new, f_new = self._rk_step(self.t, self.y, self.f, h)
        if not (np.isfinite(y_new).all() and np.isfinite(f_new).all()):
            states = sorted(self._stages + [(t_new, y_new)], key=lambda p: p[0])
            finite = [(ts, ys) for ts, ys in states if np.isfinite(ys).all()]
            raise StepFailed(Outcome.FIXED_STEP_NONFINITE.message(t0=self.t, t1=t_new), finite)
        self._accept(t_new, y_new, f_new, h)

    def _step_adaptive(self) -> None:
        t, y = self.t, self.y
        # Snap to the bound within ten float spacings of t (as scipy does) ...
        min_step = 10 * np.abs(np.nextafter(t, np.inf) - t)
        # ... but fail below ten spacings of the run's largest time (step_floor).
        floor = step_floor(t, self.t_bound)
        h = min(self.h, self.max_step)
        rejected = False
        exponent = -1.0 / (self.error_order + 1)
        while True:
            if h < floor:
                message = Outcome.STEP_UNDERFLOW.message(min_step=floor, t=t)
                raise StepFailed(message, collapse=True)
            t_new = t + h
            if t_new > self.t_bound or self.t_bound - t_new < min_step:
                t_new = self.t_bound
            h = t_new - t
            with np.errstate(all="ignore"):
                y_new, f_new = self._rk_step(t, y, self.f, h)
                scale = self.atol + np.maximum(np.abs(y), np.abs(y_new)) * self.rtol
                err = _rms(h * (self.E @ self.K) / scale)
            if not np.isfinite(err):
                # A trial stage met a singularity: shrink hard and retry.
                h *= MIN_FACTOR
                rejected = True
                self.nrejected += 1
                continue
            if err < 1.0:
                factor = MAX_FACTOR if err == 0 else min(MAX_FACTOR, SAFETY * err**exponent)
                if rejected:
                    factor = min(1.0, factor)
                self.h = h * factor
                break
            h *= max(MIN_FACTOR, SAFETY * err**exponent)
            rejected = True
            self.nrejected += 1
        self._accept(t_new, y_new, f_new, h)

    def _accept(self, t_new, y_new, f_new, h) -> None:
        self.t_old, self.y_old, self.f_old = self.t, self.y, self.f
        self.h_last = h
        self.t, self.y, self.f = t_new, y_new, f_new

    def _initial_step(self) -> float:
        """Hairer, Nørsett & Wanner (1993), II.4: a first step of the right scale.

        As scipy's ``select_initial_step``, capped by the span. Where the scaled norms
        overflow (a right-hand side near the float range: ``d1 = inf`` makes the first
        guess 0, ``d0 = d1 = inf`` NaN) the estimate is 0, below every
        :func:`step_floor`: the first trial step fails as a step-size collapse
        (``STEP_UNDERFLOW`` at ``t0``), the run's outcome for a state it cannot step
        from, with no right-hand side evaluated for the estimate.
        """
        y, f = self.y, self.f
        scale = self.atol + np.abs(y) * self.rtol
        d0, d1 = _rms(y / scale), _rms(f / scale)
        h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
        span = self.t_bound - self.t
        if not (h0 > 0.0 and span > 0.0):  # 0 or NaN: the norms overflowed (or no span)
            return 0.0
        h0 = min(h0, span)
        with np.errstate(all="ignore"):
            f1 = self.fun(self.t + h0, y + h0 * f)
        self.nfev += 1
        d2 = _rms((f1 - f) / scale) / h0
        if not np.isfinite(d2):
            return h0
        if d1 <= 1e-15 and d2 <= 1e-15:
            h1 = max(1e-6, h0 * 1e-3)
        else:
            h1 = (0.01 / max(d1, d2)) ** (1.0 / (self.order + 1))
        return min(100 * h0, h1, span)

    # -- dense output ------------------------------------------------------
    def dense_output(self):
        """Interpolant over the last step: a callable ``t -> y``."""
        t0, h, y0, y1 = self.t_old, self.h_last, self.y_old, self.y
        f0, f1 = self.f_old, self.f
        if getattr(self, "P", None) is not None:
            Q = self.K.T @ self.P
            return PolyDense(t0, h, y0, Q)
        return HermiteDense(t0, h, y0, y1, f0, f1)


class PolyDense:
    """``y(t0 + θh) = y0 + h Q [θ, θ^2, ..., θ^p]`` (continuous RK extension)."""

    def __init__(self, t0, h, y0, Q):
        self.t0, self.h, self.y0, self.Q = t0, h, y0, Q
        self.p = np.arange(1, Q.shape[1] + 1)

    def __call__(self, t):
        theta = (t - self.t0) / self.h
        return self.y0 + self.h * (self.Q @ theta**self.p)


class HermiteDense:
    """Cubic Hermite interpolant from the endpoint values and slopes (3rd order)."""

    def __init__(self, t0, h, y0, y1, f0, f1):
        self.t0, self.h, self.y0, self.y1, self.f0, self.f1 = t0, h, y0, y1, f0, f1

    def __call__(self, t):
        s = (t - self.t0) / self.h
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s * s * (3 - 2 * s)
        h11 = s * s * (s - 1)
        return h00 * self.y0 + h10 * self.h * self.f0 + h01 * self.y1 + h11 * self.h * self.f1


class RK4(RungeKutta):
    """The classical fixed-step fourth-order Runge-Kutta method."""

    C = np.array([0.0, 0.5, 0.5, 1.0])
    A = np.array([[0, 0, 0, 0], [0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 1.0, 0]], float)
    B = np.array([1, 2, 2, 1], float) / 6.0
    order = 4
    n_stages = 4


class DormandPrince(RungeKutta):
    """Dormand-Prince 5(4) (Dormand & Prince 1980), FSAL, with a 4th-order dense output.

    Coefficients as in Hairer, Nørsett & Wanner, *Solving ODEs I*, and scipy's
    ``RK45`` (dense output by Shampine 1986).
    """

    C = np.array([0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1])
    A = np.array(
        [
            [0, 0, 0, 0, 0],
            [1 / 5, 0, 0, 0, 0],
            [3 / 40, 9 / 40, 0, 0, 0],
            [44 / 45, -56 / 15, 32 / 9, 0, 0],
            [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0],
            [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656],
        ]
    )
    A = np.hstack([A, np.zeros((6, 1))])
    B = np.array([35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
    E = np.array([-71 / 57600, 0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])
    P = np.array(
        [
            [1, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
            [0, 0, 0, 0],
            [0, 131558114200 / 32700410799, -68118460800 / 10900136933, 87487479700 / 32700410799],
            [0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
            [
                0,
                127303824393 / 49829197408,
                -318862633887 / 49829197408,
                701980252875 / 199316789632,
            ],
            [0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
            [0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423],
        ]
    )
    order = 5
    error_order = 4
    n_stages = 6
