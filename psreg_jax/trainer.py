"""Training: optax optimiser, jitted (data-parallel) train step, orbax checkpoints, resume, periodic
validation with the best checkpoint kept (the `psreg_jax.training` package, gathered here).

`train_and_evaluate(config, workdir)` is what `python -m psreg_jax.train` calls. The fine stage
is trained on ground-truth node correspondences (sampled targets), as the reference does.
Several processes (`psreg_jax.runtime.distributed.initialize`) train one model on a global mesh: each
loads its share of every batch, only process 0 writes metrics, TensorBoard and config files,
orbax writes the checkpoints together with every process's iterator state.
Metrics stay on the device between log points: they are fetched every `train.log_every` steps
(and before every checkpoint, so a non-finite step is never saved).

The parts: training/step.py (optimiser, loss and gradient, the jitted steps, the mesh),
training/workdir.py (signature, lock), training/state.py (orbax checkpoints, initial and pretrained
state), training/metric_log.py, training/validation.py, training/loop.py (the loop, stop requests).
"""

from psreg_jax.training.loop import DeviceBatches, StopRequest, train_and_evaluate
from psreg_jax.training.metric_log import MetricLog
from psreg_jax.training.state import Checkpoints, _own_iterator_state, initial_state, pretrained_variables, put_state
from psreg_jax.training.step import (TrainState, data_mesh, lr_schedule, make_eval_step, make_grad_fn, make_optimizer,
                                     make_train_step, pair_losses)
from psreg_jax.training.validation import SubsetPairs, Validator, dataclass_replace
from psreg_jax.training.workdir import IncompatibleCheckpointError, WorkdirBusyError, WorkdirLock, prepare_workdir

__all__ = ["Checkpoints", "DeviceBatches", "IncompatibleCheckpointError", "MetricLog", "StopRequest", "SubsetPairs",
           "TrainState", "Validator", "WorkdirBusyError", "WorkdirLock", "_own_iterator_state", "data_mesh",
           "dataclass_replace", "initial_state", "lr_schedule", "make_eval_step", "make_grad_fn", "make_optimizer",
           "make_train_step", "pair_losses", "prepare_workdir", "pretrained_variables", "put_state",
           "train_and_evaluate"]
