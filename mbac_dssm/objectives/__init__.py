"""Losses and constraint controllers: ELBO + REWO, the curriculum (Bayesian update) constraint."""
from mbac_dssm.objectives.constraints import REWO, ConstraintMultiplier, klushyn_f
from mbac_dssm.objectives.curriculum import (METHODS, BayesianUpdateLoss, diagonal_fisher,
                                             initial_lr_scales, negative_elbo, set_phase_lr,
                                             world_model_fisher, world_model_param_groups)
from mbac_dssm.objectives.elbo import DVBFLoss

__all__ = ["REWO", "ConstraintMultiplier", "klushyn_f", "METHODS", "BayesianUpdateLoss",
           "diagonal_fisher", "initial_lr_scales", "negative_elbo", "set_phase_lr",
           "world_model_fisher", "world_model_param_groups",
           "DVBFLoss"]
