"""Monte Carlo localization in a grid map (the paper's eq. 4–5).

Public API (stable; the off-board peer ``quadd ground`` builds on it):

* :func:`load_likelihood_field` / :class:`LikelihoodField` — the map's precomputed sensor model.
* :class:`ParticleFilter` / :class:`FilterParams` / :class:`Estimate` — the pure filter.
* :class:`OnboardLocalizer` — the filter fed with odometry and projected scans (on board in the
  estimation worker, or off board from telemetry), returning bus messages.
"""

from quadd.estimation.mcl.estimate import Estimate
from quadd.estimation.mcl.filter import ParticleFilter
from quadd.estimation.mcl.likelihood import (
    LikelihoodField,
    build_likelihood_field,
    load_likelihood_field,
)
from quadd.estimation.mcl.params import FilterParams

__all__ = [
    "Estimate",
    "FilterParams",
    "LikelihoodField",
    "ParticleFilter",
    "build_likelihood_field",
    "load_likelihood_field",
]
