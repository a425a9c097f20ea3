"""Protocol assembly: a scenario's ``[protocol]`` table to a :class:`Protocol`.

Also holds each protocol's name and options table, which the scenario schema reads.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..model.obstacles import ObstacleField
from ..model.potentials import get_kernel
from .base import Protocol, SumProtocol
from .filters import CBFFilter, Saturated, default_d_min
from .linear_consensus import LinearConsensusTerm
from .olfati_saber import GammaAgent, OlfatiSaberTerm
from .paper import (
    FormationTerm,
    ObstacleAvoidanceTerm,
    PaperProtocol,
    ReferenceVelocityTerm,
    VelocityConsensusTerm,
)
from .user import UserLawTerm, bind_law, is_user_name

if TYPE_CHECKING:
    from ..scenario import Scenario

__all__ = [
    "PROTOCOL_NAMES",
    "PROTOCOL_OPTIONS",
    "build_protocol",
    "build_paper_protocol",
    "user_protocol",
    "aligned_offsets",
    "olfati_saber_term",
]

PROTOCOL_NAMES = ("paper", "linear-consensus", "olfati-saber")
# Parameters of the rival protocols: (default, must be positive). ``None``: derived.
PROTOCOL_OPTIONS = {
    "linear-consensus": {"k_p": (1.0, True), "k_v": (2.0, True)},
    "olfati-saber": {
        "d": (None, True),
        "ratio": (1.2, True),
        "beta_ratio": (0.6, True),
        "eps": (0.1, True),
        "a": (5.0, True),
        "b": (5.0, True),
        "h_alpha": (0.2, True),
        "h_beta": (0.9, True),
        "c1_alpha": (3.0, True),
        "c1_beta": (20.0, True),
        "c1_gamma": (5.0, True),
        "c2_alpha": (None, True),
        "c2_beta": (None, True),
        "c2_gamma": (None, True),
    },
    "cbf": {"margin": (0.1, False), "d_min": (None, False), "k0": (4.0, True), "k1": (4.0, True)},
}


def build_protocol(scenario: Scenario) -> Protocol:
    """The scenario's control law: ``[protocol] name``, then saturation or the CBF filter.

    ``"paper"`` is Wang & Li 2020, eq. (16) (with the reference term if given);
    ``"linear-consensus"`` adds the paper's obstacle (and reference) terms;
    ``"olfati-saber"`` is Algorithm 3 with its own β- and γ-terms; ``"module:Class"`` a
    :class:`~formsim.protocols.user.UserLaw` (:func:`user_protocol`). Every protocol
    carries the paper's ``V`` (eq. 17) so that all are measured the same way.
    """
    paper = build_paper_protocol(scenario)
    p = scenario.protocol
    if is_user_name(p.base):
        nominal = user_protocol(scenario, paper)
    elif p.base == "paper":
        nominal = paper
    elif p.base == "linear-consensus":
        term = LinearConsensusTerm(
            scenario.graph.adjacency,
            _aligned_offsets(scenario),
            p.option("linear-consensus", "k_p"),
            p.option("linear-consensus", "k_v"),
        )
        extra = (paper.reference,) if paper.reference is not None else ()
        nominal = SumProtocol("linear-consensus", (term, paper.obstacle, *extra), paper)
    else:
        nominal = SumProtocol("olfati-saber", (olfati_saber_term(scenario, paper),), paper)
    act = scenario.actuator
    if p.cbf:
        margin, d_min = p.option("cbf", "margin"), p.option("cbf", "d_min")
        if d_min is None:
            d_min = default_d_min(scenario.collision_distance, margin)
        return CBFFilter(
            nominal,
            paper.obstacle.field,
            margin=margin,
            d_min=d_min,
            k0=p.option("cbf", "k0"),
            k1=p.option("cbf", "k1"),
            u_max=act.u_max,
            mode=act.saturation,
        )
    if act.u_max is not None:
        return Saturated(nominal, act.u_max, act.saturation)
    return nominal


def user_protocol(scenario: Scenario, paper: PaperProtocol) -> SumProtocol:
    """A user law's protocol: ``mode = "add"``, the paper's terms then the law's;
    ``"replace"``, the law's term, the paper's obstacle term if ``obstacle``, and the
    reference term where the scenario has one (as the rivals keep it)."""
    law, values = bind_law(scenario)
    term = UserLawTerm(law, values)
    if law.mode == "add":
        terms = (*paper.terms, term)
    else:
        kept = (paper.obstacle,) if law.obstacle else ()
        ref = (paper.reference,) if paper.reference is not None else ()
        terms = (term, *kept, *ref)
    return SumProtocol(scenario.protocol.base, terms, paper)


def aligned_offsets(scenario: Scenario) -> np.ndarray:
    """Public name of :func:`_aligned_offsets`, for user laws that need one realisation
    of the formation (displacement or bearing laws)."""
    return _aligned_offsets(scenario)


def _aligned_offsets(scenario: Scenario) -> np.ndarray:
    """Formation offsets ``p`` for displacement-based laws, rotated to the initial state.

    ``h`` fixes a shape only up to rotation and reflection; a displacement law needs
    one realisation. The fairest is the one closest to where the agents start: the
    orthogonal Procrustes fit of the formation's points to the initial positions.
    """
    from scipy.linalg import orthogonal_procrustes

    p = scenario.formation.points - scenario.formation.points.mean(axis=0)
    x0 = scenario.positions - scenario.positions.mean(axis=0)
    rot, _ = orthogonal_procrustes(p, x0)
    return p @ rot


def olfati_saber_term(scenario: Scenario, paper: PaperProtocol) -> OlfatiSaberTerm:
    """The scenario's Olfati-Saber law (Algorithm 3), its γ-agent at the initial centroid."""
    p = scenario.protocol
    opts = {k: p.option("olfati-saber", k) for k in PROTOCOL_OPTIONS["olfati-saber"] if k != "d"}
    d = p.option("olfati-saber", "d")
    if d is None:  # the lattice spacing: the formation's nearest-neighbour distance
        h = scenario.formation.distances
        d = float(h[h > 0].min()) if scenario.n > 1 else 1.0
    leader = GammaAgent(
        scenario.positions.mean(axis=0), scenario.velocities.mean(axis=0), paper.reference
    )
    return OlfatiSaberTerm(d, paper.obstacle.field, leader, **opts)


def build_paper_protocol(scenario: Scenario) -> PaperProtocol:
    """Wang & Li 2020 eq. (16) for the scenario (plus its reference term)."""
    p = scenario.protocol
    a = scenario.graph.adjacency
    weights = np.ones_like(a) if scenario.pairs == "all" else a
    formation = FormationTerm(p.a, get_kernel(p.kernel), scenario.formation.distances, weights)
    velocity = VelocityConsensusTerm(p.beta, a)
    field = ObstacleField(scenario.obstacles, scenario.dim)
    obstacle = ObstacleAvoidanceTerm(p.gamma, field)
    reference = None
    if scenario.reference is not None:
        mask = np.zeros(scenario.n, dtype=bool)
        mask[list(scenario.reference.agents)] = True
        ref = scenario.reference
        reference = ReferenceVelocityTerm(ref.gain, ref.velocity, mask, ref.times)
    return PaperProtocol(formation, velocity, obstacle, reference)
