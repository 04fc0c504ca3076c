"""The Pyro model: mean + residual GP + likelihood, and its batches."""

from bayes_cf.model.batch import ModelBatch, to_batch
from bayes_cf.model.car_following import PLATE, SITE_ACCEL, SITE_STATES, CarFollowingModel

__all__ = ["CarFollowingModel", "ModelBatch", "PLATE", "SITE_ACCEL", "SITE_STATES", "to_batch"]
