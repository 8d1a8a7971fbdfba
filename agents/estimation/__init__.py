"""Bayesian estimation of the hidden ``theta = (m, l)``: particle filter, credible regions,
the forward-shrinking ambiguity set and an identifiability diagnostic (paper Section 6)."""

from riskmpc.agents.estimation.ambiguity import AmbiguitySet
from riskmpc.agents.estimation.fisher import FisherInformation
from riskmpc.agents.estimation.grid import GridPosterior
from riskmpc.agents.estimation.misspecification import MisspecificationTest
from riskmpc.agents.estimation.particle_filter import DEGENERACY_D2, FilterStep, ParticleFilter
from riskmpc.agents.estimation.regions import (
                                               REGION_KINDS,
                                               BoxRegion,
                                               CredibleRegion,
                                               HPDRegion,
                                               credible_region,
                                               weighted_quantile,
)
from riskmpc.agents.estimation.resampling import RESAMPLING_SCHEMES, get_scheme, resample

__all__ = ["AmbiguitySet", "BoxRegion", "CredibleRegion", "DEGENERACY_D2", "FilterStep",
           "FisherInformation", "GridPosterior", "HPDRegion", "MisspecificationTest",
           "ParticleFilter", "REGION_KINDS", "RESAMPLING_SCHEMES", "credible_region",
           "get_scheme", "resample", "weighted_quantile"]
