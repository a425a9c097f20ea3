"""Compiled (numba) filters and user kernels for the dense right-hand side.

Twins of :mod:`formsim.protocols.filters` and of
:class:`~formsim.model.potentials.UserKernel`:

- :func:`saturate_block`: actuator saturation, :func:`formsim.protocols.filters.saturate`
  (modes ``"norm"`` and ``"component"``), applied to the nominal input that the law left
  in the right-hand side's velocity half. :func:`formsim.backends.dense._rhs_ws` and
  ``_rhs_ws_par`` call it once, after the law, as a post-pass over the agents.
- :func:`cbf_block`: the CBF safety filter, :meth:`formsim.protocols.filters.CBFFilter.control`
  for one state, through :func:`formsim.backends.qp.cbf_filter`; the same post-pass slot,
  over the whole state at once (pair constraints couple the agents). With ``+cbf`` the
  input bound is the filter's (``CBFFilter.u_max``) and :func:`saturate_block` is not run.
- :func:`user_kernel` compiles a user kernel's ``ds(s, h)`` into a numba ``cfunc`` of
  signature ``float64(float64, float64)``, a first-class function
  (``numba.types.FunctionType``) carried in :class:`~formsim.backends.dense.CompiledParams`;
  :func:`pairs_user` is the formation sum (eq. 10) calling it through its pointer. The
  named kernels carry a fixed dummy of the same type (:func:`no_user_kernel`), so the
  params' numba type is the same for every scenario and the cached kernels stay cached:
  a second process loads them, and a different user kernel is a different pointer,
  never a stale compiled copy.

The user's ``ds`` is compiled once per callable and process (a weak cache); numba freezes
the globals and closure values it reads at that moment, as it does for any jitted
function. A callable numba cannot compile, or whose compiled values disagree with the
callable's own on a test grid, is refused with the reason (:func:`user_kernel` raises
``NotImplementedError``), and ``backend="auto"`` runs the numpy reference.
"""

from __future__ import annotations

import math
import weakref

import numpy as np
from numba import float64, njit, types
from numba.extending import overload

from ..model.potentials import KERNEL_CODES, KERNELS, UserKernel
from ._cache import stamp
from .qp import CBF_INFEASIBLE, CBF_OK, CBF_UNSOLVED, cbf_filter

__all__ = [
    "SAT_NONE",
    "SAT_NORM",
    "SAT_COMPONENT",
    "SAT_CODES",
    "USER_KERNEL",
    "USER_DS_SIGNATURE",
    "kernel_code",
    "user_kernel",
    "no_user_kernel",
    "saturate_block",
    "cbf_block",
    "CBF_COUNT_INFEASIBLE",
    "CBF_COUNT_UNSOLVED",
    "CBF_COUNT_LAST",
    "pairs_user",
]

_JIT = {"cache": True, "error_model": "numpy"}  # as dense: no fastmath, numpy's errors
_HOT = {**_JIT, "_nrt": False}

#: Saturation codes of ``CompiledParams.sat_mode``: none, ``"norm"``, ``"component"``.
SAT_NONE, SAT_NORM, SAT_COMPONENT = 0, 1, 2
SAT_CODES = {"norm": SAT_NORM, "component": SAT_COMPONENT}

#: Kernel code of a user kernel in ``CompiledParams.kernel``, after the named ones.
USER_KERNEL = max(KERNEL_CODES.values()) + 1

#: The type of a compiled ``∂φ/∂s (s, h)``: squared distance (m^2), desired distance (m).
USER_DS_SIGNATURE = float64(float64, float64)

_TINY = np.finfo(float).tiny  # saturate's guard against a zero norm


# ----------------------------------------------------------------------------------
# user kernels
# ----------------------------------------------------------------------------------

_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_DUMMY: list = []


def no_user_kernel():
    """The fixed ``cfunc`` that named kernels carry in place of a user ``ds`` (never
    called: their code branches to the inlined law). Returns NaN."""
    if not _DUMMY:
        from numba import cfunc

        @cfunc(USER_DS_SIGNATURE, cache=True)
        def _none(s, h):  # pragma: no cover - compiled, never called
            return np.nan

        _DUMMY.append(_none)
    return _DUMMY[0]


def _compile_ds(fn):
    """A ``cfunc`` of :data:`USER_DS_SIGNATURE` calling ``fn``, or ``(None, reason)``."""
    from numba import cfunc, njit
    from numba.core.ccallback import CFunc
    from numba.core.dispatcher import Dispatcher

    if isinstance(fn, CFunc) and fn._sig == USER_DS_SIGNATURE:
        return fn, None
    try:
        if isinstance(fn, Dispatcher):  # a numba function the user compiled
            target = fn
        elif isinstance(fn, CFunc):
            return None, f"its ds is a numba cfunc of {fn._sig}, not float64(float64, float64)"
        else:
            target = njit(error_model="numpy")(fn)

        def scalar(s, h):
            return _as_float(target(s, h))

        compiled = cfunc(USER_DS_SIGNATURE, error_model="numpy")(scalar)
    except Exception as exc:  # noqa: BLE001 - numba's errors have many types; reported
        return None, f"numba cannot compile its ds(s, h) for float64 scalars: {_first_line(exc)}"
    return compiled, None


def _as_float(x):
    """``float(x)`` of a scalar or a 0-d array (what ``np.where`` of scalars gives), in
    compiled code."""
    return float(x)


@overload(_as_float, jit_options={"cache": True})
def _as_float_impl(x):
    if isinstance(x, types.Array) and x.ndim == 0:
        return lambda x: float(x.item())
    if isinstance(x, (types.Float, types.Integer, types.Boolean)):
        return lambda x: float(x)
    return None


def _first_line(exc) -> str:
    """The informative line of a numba error (not its "Failed in ... pipeline" banner)."""
    for line in str(exc).splitlines():
        line = line.strip()
        if line and not line.startswith(("Failed in", "During:")):
            return line.rstrip(".:")
    return type(exc).__name__


def _check_ds(compiled, fn) -> str | None:
    """``None`` if the compiled ``ds`` equals the callable's on a grid of ``(s, h)``."""
    h = np.array([0.5, 1.0, 2.0, 4.0, 5.656854249492381])
    s = np.array([0.01, 0.3, 1.0, 2.5, 16.0, 40.0, 400.0])
    S, H = (a.ravel() for a in np.meshgrid(s, h))
    with np.errstate(all="ignore"):
        try:
            ref = np.broadcast_to(np.asarray(fn(S, H), dtype=float), S.shape)
        except Exception as exc:  # noqa: BLE001 - the numpy path would fail the same way
            return f"its ds(s, h) fails on arrays: {type(exc).__name__}: {exc}"
        got = np.array([compiled.ctypes(a, b) for a, b in zip(S, H, strict=True)])
    same = (got == ref) | (np.abs(got - ref) <= 1e-12 * np.maximum(1.0, np.abs(ref)))
    same |= np.isnan(got) & np.isnan(ref)
    if not same.all():
        k = int(np.argmin(same))
        return (
            f"its compiled ds({S[k]:g}, {H[k]:g}) = {float(got[k])!r} differs from the "
            f"callable's {float(ref[k])!r}"
        )
    return None


def user_kernel(kernel: UserKernel):
    """The compiled ``ds`` of ``kernel`` (a ``cfunc``, :data:`USER_DS_SIGNATURE`).

    Compiled once per callable and process. Raises ``NotImplementedError`` naming why
    when numba cannot compile it or its values disagree with the callable's.
    """
    fn = kernel._ds
    try:
        hit = _COMPILED.get(fn)
    except TypeError:  # not weakly referenceable: compiled at every call
        hit = None
    if hit is None:
        compiled, why = _compile_ds(fn)
        if compiled is not None:
            why = _check_ds(compiled, fn)
            compiled = None if why else compiled
        hit = (compiled, why)
        try:
            _COMPILED[fn] = hit
        except TypeError:
            pass
    compiled, why = hit
    if compiled is None:
        raise NotImplementedError(f"user kernel {kernel.name!r}: {why}")
    return compiled


def kernel_code(kernel):
    """``(code, ds)`` of a kernel for ``CompiledParams``: a named kernel's code from
    ``KERNEL_CODES`` with :func:`no_user_kernel`, or :data:`USER_KERNEL` with the user's
    compiled ``ds``. Raises ``NotImplementedError`` for any other kernel."""
    if type(kernel) is KERNELS.get(getattr(kernel, "name", None)):
        return KERNEL_CODES[kernel.name], no_user_kernel()
    if isinstance(kernel, UserKernel):
        return USER_KERNEL, user_kernel(kernel)
    raise NotImplementedError(
        f"kernel {kernel!r}: a Kernel subclass is not compiled (wrap its value and ds in "
        "a UserKernel)"
    )


# ----------------------------------------------------------------------------------
# compiled laws
# ----------------------------------------------------------------------------------


@njit(**_HOT)
def pairs_user(X, F, S, hT, awT, wst, i0, i1, n, d, ds):
    """``F[:, i] += Σ_j c_ij (x_i - x_j)`` with a user ``ds``, ``i0 <= i < i1``, any d.

    As ``dense._pairs_gen`` (``c_ij = 2 a w_ij ds(s_ij, h_ij)``, ``s = 1`` at ``i == j``
    as in ``FormationTerm``, eq. 10), the kernel called through its pointer ``ds``.
    """
    for j in range(n):
        jw = j * wst
        for i in range(i0, i1):
            S[0, i] = 0.0
        for k in range(d):
            xjk = X[k, j]
            for i in range(i0, i1):
                t = X[k, i] - xjk
                S[0, i] += t * t
        for i in range(i0, i1):
            si = 1.0 if i == j else S[0, i]
            S[0, i] = awT[jw, i] * ds(si, hT[j, i])
        for k in range(d):
            xjk = X[k, j]
            for i in range(i0, i1):
                F[k, i] += S[0, i] * (X[k, i] - xjk)


@njit(**_HOT)
def saturate_block(out, n, d, u_max, mode):
    """:func:`formsim.protocols.filters.saturate` in place on ``out[n d:]`` (the inputs).

    ``mode`` :data:`SAT_NORM`: ``u_i min(1, u_max / max(‖u_i‖, tiny))``; :data:`SAT_COMPONENT`:
    each ``u_ik`` clipped to ``[-u_max, u_max]``; NaN propagates as in numpy's
    ``minimum``/``maximum``/``clip``. ``u_max`` in m/s².
    """
    nd = n * d
    if mode == SAT_COMPONENT:
        for j in range(nd, 2 * nd):
            u = out[j]
            if u > u_max:
                out[j] = u_max
            elif u < -u_max:
                out[j] = -u_max
        return
    for i in range(n):
        b = nd + i * d
        ss = 0.0
        for k in range(d):
            ss += out[b + k] * out[b + k]
        norm = math.sqrt(ss)
        den = norm if (norm != norm or norm > _TINY) else _TINY
        r = u_max / den
        scale = r if (r != r or r < 1.0) else 1.0
        for k in range(d):
            out[b + k] = out[b + k] * scale


#: Entries of :func:`cbf_block`'s counter ``count`` (int64, 3): the evaluations whose
#: conditions could not all hold (``CBFFilter.infeasible``), those whose relaxed QP failed
#: too (``CBFFilter.unsolved``), and the status of the last evaluation
#: (:data:`formsim.backends.qp.CBF_OK`, ...).
CBF_COUNT_INFEASIBLE, CBF_COUNT_UNSOLVED, CBF_COUNT_LAST = 0, 1, 2


@njit(**_HOT)
def cbf_block(y, out, n, d, p, un, work, iwork, count):
    """The CBF filter in place on ``out[n d:]``: the law's input there is ``u_nom``.

    ``y`` is the flat state ``[x.ravel(), v.ravel()]``; ``p`` the
    :class:`~formsim.backends.dense.CompiledParams` (obstacles ``centers``, ``radius`` and
    the ``cbf_*`` fields: ``CBFFilter``'s ``margin``, ``d_min``, ``k0``, ``k1``, ``u_max``
    and the bound code of :func:`formsim.backends.qp.cbf_bound_code`). ``un`` ``(n, d)``
    receives a copy of ``u_nom``; ``work``, ``iwork`` are the filter's scratch
    (:func:`formsim.backends.qp.cbf_work_size`). ``count`` is updated as
    ``CBFFilter.infeasible`` / ``unsolved`` are (:data:`CBF_COUNT_INFEASIBLE`, ...).
    """
    nd = n * d
    for i in range(n):
        for k in range(d):
            un[i, k] = out[nd + i * d + k]
    x = y[:nd].reshape((n, d))
    v = y[nd : 2 * nd].reshape((n, d))
    u = out[nd : 2 * nd].reshape((n, d))
    status = cbf_filter(
        x,
        v,
        un,
        p.centers,
        p.ob_vel,
        p.radius,
        p.cbf_margin,
        p.cbf_d_min,
        p.cbf_k0,
        p.cbf_k1,
        p.cbf_u_max,
        p.cbf_bound,
        u,
        work,
        iwork,
    )
    if status == CBF_INFEASIBLE or status == CBF_UNSOLVED:
        count[CBF_COUNT_INFEASIBLE] += 1
    if status == CBF_UNSOLVED:
        count[CBF_COUNT_UNSOLVED] += 1
    count[CBF_COUNT_LAST] = status
    if status != CBF_OK and status != CBF_INFEASIBLE and status != CBF_UNSOLVED:
        for j in range(nd, 2 * nd):  # the work arrays were too small: no input at all
            out[j] = np.nan


# Every cached kernel above is keyed on all the compiled sources (backends._cache).
stamp(globals())
