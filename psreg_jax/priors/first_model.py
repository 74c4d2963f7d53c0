"""The first model's prior of each training sample, inside the data pipeline (PEAL / PSReg's
first stage): read from its dumped files (`FilePriors`, prior.train_source = 'file') or computed by
the prior model on the augmented pair (`ModelPriors`, prior.train_source = 'model').
Each maps a loaded sample dict to the same dict with `prior_transform` [4, 4] added."""

from __future__ import annotations

import threading

from psreg_jax.priors.sources import NpzPriorFile


class FilePriors:
    """prior.train_source = 'file': the first model's estimate for a loaded pair, read from
    `<prior.file_root>/<scene>/<ref_frame>_<src_frame>.npz` (written by `psreg-dump-priors`)."""

    def __init__(self, root: str):
        if not root:
            raise ValueError("prior.train_source = 'file' needs prior.file_root: dump the first model's priors with "
                             "`psreg-dump-priors --config CFG --checkpoint PRIOR_MODEL --split SPLIT "
                             "--out DIR` and set prior.file_root=DIR")
        self.reader = NpzPriorFile(root)

    def __call__(self, sample: dict) -> dict:
        if sample.get("scene") is None or sample.get("ref_frame", -1) < 0 or sample.get("src_frame", -1) < 0:
            raise ValueError("prior.train_source = 'file' needs pairs with scene, ref_frame and src_frame "
                             "(3DMatch-format datasets); for datasets that draw crops per epoch use "
                             "prior.train_source = 'model'")
        prior = self.reader(None, None, scene=sample["scene"], ref_frame=sample["ref_frame"],
                            src_frame=sample["src_frame"])
        return {**sample, "prior_transform": prior}


class ModelPriors:
    """prior.train_source = 'model': the prior model (prior.model_checkpoint) registers every
    augmented training pair. Loaded on first use in each process (pickles as its path, so grain
    workers load their own); one pair at a time (grain's reader threads would otherwise load and
    compile it several times over).

    load_prior_model: checkpoint -> prior source (`psreg_jax.registration.api.load_prior_model`); a module-level
    function, so that it pickles by name."""

    def __init__(self, checkpoint: str, load_prior_model=None):
        if not checkpoint:
            raise ValueError("prior.train_source = 'model' needs prior.model_checkpoint: an export or workdir "
                             "of the prior model (e.g. one trained with configs/geotransformer_*.py)")
        if load_prior_model is None:
            raise ValueError("prior.train_source = 'model' needs load_prior_model (psreg_jax.registration.api.load_prior_model) "
                             "to load the prior model")
        self.checkpoint, self.load_prior_model = checkpoint, load_prior_model
        self._prior, self._lock = None, threading.Lock()

    def __getstate__(self):
        return {"checkpoint": self.checkpoint, "load_prior_model": self.load_prior_model}

    def __setstate__(self, state):
        self.__init__(state["checkpoint"], state["load_prior_model"])

    def __call__(self, sample: dict) -> dict:
        with self._lock:
            if self._prior is None:
                self._prior = self.load_prior_model(self.checkpoint)
            prior = self._prior(sample["ref_points"], sample["src_points"])
        return {**sample, "prior_transform": prior}
