"""Stage 1 of MaskFuser: masked cross-modal pretraining, on frames rendered in the training loop.

    python -m experiments.pretrain                      # cpu preset
    python -m experiments.pretrain --config tiny --steps 4 --out_dir runs/tiny_pretrain

See `python -m experiments.pretrain --help` and experiments/training_cli.py.
"""

import sys

from .training_cli import run

if __name__ == "__main__":
  sys.exit(run("pretrain", prog=f"python -m {__spec__.name}"))
