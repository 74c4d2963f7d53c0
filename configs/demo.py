"""CPU-sized PSReg for the demo: packaged objects, ModelNet protocol, narrow model, <= 15 min train.

Training priors are the ground truth perturbed (up to 15 deg / 0.1) or, 30 % of the time, a
random motion, so the model learns to use a prior and to ignore a wrong one; at evaluation the
prior is FPFH + RANSAC followed by the model's own estimate (prior.iterations passes).
"""

from .common import object_config


def get_config():
    c = object_config()  # the whole setting; the demo is its 15-minute run
    c.name = "demo"
    return c
