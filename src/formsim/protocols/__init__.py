"""Control protocols: sums of terms mapping states ``(..., n, d)`` to inputs."""

from .base import Protocol, Term
from .filters import CBFFilter, Saturated, saturate
from .linear_consensus import LinearConsensusTerm, consensus_gain_margin
from .olfati_saber import OlfatiSaberTerm
from .base import SumProtocol
from .paper import PaperProtocol
from .paper import (
    FormationTerm,
    ObstacleAvoidanceTerm,
    ReferenceVelocityTerm,
    VelocityConsensusTerm,
)

__all__ = [
    "Protocol",
    "Term",
    "PaperProtocol",
    "SumProtocol",
    "FormationTerm",
    "VelocityConsensusTerm",
    "ObstacleAvoidanceTerm",
    "ReferenceVelocityTerm",
    "LinearConsensusTerm",
    "consensus_gain_margin",
    "OlfatiSaberTerm",
    "Saturated",
    "CBFFilter",
    "saturate",
]
