"""Training: state, the paper's optimizer, the pure data-parallel update, in-loop rollouts on the driving world, checkpoints, runs."""

from mfjax.train.optimizer import decay_step, learning_rate_schedule, make_optimizer, set_decay_step
from mfjax.train.parallel import DATA_AXIS, data_mesh, maybe_initialize_distributed, parallel_update, replicate, shard_batch
from mfjax.train.state import TrainState, create_train_state, init_train_state, program_config
from mfjax.train.step import make_update_fn, stage_masking

__all__ = [
    "DATA_AXIS",
    "TrainState",
    "create_train_state",
    "init_train_state",
    "data_mesh",
    "decay_step",
    "learning_rate_schedule",
    "make_optimizer",
    "make_update_fn",
    "maybe_initialize_distributed",
    "parallel_update",
    "program_config",
    "replicate",
    "set_decay_step",
    "shard_batch",
    "stage_masking",
]

from mfjax.train.checkpoint import Checkpointer, restore_params  # noqa: E402
from mfjax.train.loop import run_training, synthetic_batch_fn, train_stage  # noqa: E402
from mfjax.train.metrics import MetricsWriter, plot_loss_curves, read_metrics  # noqa: E402

__all__ += ["Checkpointer", "MetricsWriter", "plot_loss_curves", "read_metrics", "restore_params", "run_training", "synthetic_batch_fn",
            "train_stage"]

from mfjax.exceptions import CheckpointMismatchError, IntegrityError, NonFiniteError, RunLockedError, TrainingInterrupted  # noqa: E402
from mfjax.train.run_lock import RunLock  # noqa: E402

__all__ += ["CheckpointMismatchError", "IntegrityError", "NonFiniteError", "RunLock", "RunLockedError", "TrainingInterrupted"]
