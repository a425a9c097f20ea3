"""Control protocols: sums of terms mapping states ``(..., n, d)`` to inputs."""

from .base import Protocol, Term
from .paper import PaperProtocol
from .terms import (
           FormationTerm,
           ObstacleAvoidanceTerm,
           ReferenceVelocityTerm,
           VelocityConsensusTerm,
)

__all__ = ["Protocol", "Term", "PaperProtocol", "FormationTerm", "VelocityConsensusTerm",
           "ObstacleAvoidanceTerm", "ReferenceVelocityTerm"]
