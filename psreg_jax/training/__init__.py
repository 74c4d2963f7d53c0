"""Training: optax optimiser, jitted (data-parallel) train step, orbax checkpoints, resume, periodic
validation with the best checkpoint kept.

`train_and_evaluate(config, workdir)` is what `python -m psreg_jax.train` calls. The fine stage
is trained on ground-truth node correspondences (sampled targets), as the reference does.
Several processes (`psreg_jax.runtime.distributed.initialize`) train one model on a global mesh: each
loads its share of every batch, only process 0 writes metrics, TensorBoard and config files,
orbax writes the checkpoints together with every process's iterator state.
Metrics stay on the device between log points: they are fetched every `train.log_every` steps
(and before every checkpoint, so a non-finite step is never saved).

The parts: step.py (optimiser, loss and gradient, the jitted steps), workdir.py (signature, lock),
state.py (orbax checkpoints, initial and pretrained state), metric_log.py, validation.py,
loop.py (the loop, stop requests), exported_step.py (the train step kept compiled across restarts).
"""

from psreg_jax.training.loop import DeviceBatches, StopRequest, train_and_evaluate
from psreg_jax.training.metric_log import MetricLog
from psreg_jax.training.state import Checkpoints, initial_state, pretrained_variables, put_state
from psreg_jax.training.step import (TrainState, lr_schedule, make_eval_step, make_grad_fn, make_optimizer,
                                     make_train_step, pair_losses)
from psreg_jax.training.validation import SubsetPairs, Validator
from psreg_jax.training.workdir import IncompatibleCheckpointError, WorkdirBusyError, WorkdirLock, prepare_workdir

__all__ = ["Checkpoints", "DeviceBatches", "IncompatibleCheckpointError", "MetricLog", "StopRequest", "SubsetPairs",
           "TrainState", "Validator", "WorkdirBusyError", "WorkdirLock", "initial_state", "lr_schedule",
           "make_eval_step", "make_grad_fn", "make_optimizer", "make_train_step", "pair_losses", "prepare_workdir",
           "pretrained_variables", "put_state", "train_and_evaluate"]
