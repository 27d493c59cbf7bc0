"""Stage 2 of MaskFuser: driving imitation (waypoints + auxiliary losses), from a pretraining run or scratch.

    python -m experiments.train --init_from runs/cpu_maskfuser_pretrain
    python -m experiments.train --variant transfuser     # a baseline, from scratch

See `python -m experiments.train --help` and experiments/training_cli.py.
"""

import sys

from .training_cli import run

if __name__ == "__main__":
  sys.exit(run("imitation", prog=f"python -m {__spec__.name}"))
