"""What the dense engine (:mod:`~formsim.backends.dense`) and the rival laws
(:mod:`~formsim.backends.rivals`) both compile against, so that neither imports the other
the wrong way round (``dense`` calls ``rivals``): numba's options, the law codes, the
right-hand-side workspace slots and the paper's obstacle law, which linear consensus
shares.
"""

from __future__ import annotations

import math

from numba import njit

from ._cache import stamp

__all__ = ["LAW_CODES"]

_JIT = {"cache": True, "error_model": "numpy"}  # fastmath stays off: results must not drift
# Kernels that allocate nothing run without numba's reference counting: with it, every
# array reached through ``p`` or ``ws`` costs an atomic incref/decref pair per call that
# numba's pruning pass does not always remove (about 0.6 us per right-hand side at n=4).
_HOT = {**_JIT, "_nrt": False}

#: The integer code of each compiled law (``CompiledParams.law``): the paper's eq. (16)
#: in :mod:`~formsim.backends.dense`, the rivals in :mod:`~formsim.backends.rivals`.
LAW_CODES = {"paper": 0, "linear-consensus": 1, "olfati-saber": 2}
LAW_PAPER, LAW_LINEAR_CONSENSUS, LAW_OLFATI_SABER = 0, 1, 2

# Slots of the right-hand-side workspace (dense._workspace): X (d, n) positions, F (d, n),
# Fv, Fo (n, d), Vr (1, d) v_ref(t), S (1, n) scratch, U (n, d), W (n, 4d) scratch, Lr
# (2, d) the γ-agent. dense.TERM_SLOTS says which term each law leaves where.
WS_X, WS_F, WS_FV, WS_FO, WS_VR, WS_S, WS_U, WS_W, WS_LR = range(9)


@njit(**_HOT)
def _obstacle_ds2(c, r2, big_r2, q):
    """``2 ∂U/∂(δ^2)`` at ``q = δ^2 <= R^2`` with ``c = -2γ (R^2 - r^2)`` (eqs. 13-14).

    Times ``(x_i - O)`` it is the gradient of eq. (14). For ``q <= r^2`` the same rational
    expression continues, as :func:`~formsim.model.potentials.obstacle_potential_ds`.
    """
    return 2.0 * ((c * (big_r2 - q)) / math.pow(q - r2, 3.0))


# Every cached kernel above is keyed on all the compiled sources (backends._cache).
stamp(globals())
