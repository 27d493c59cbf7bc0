"""Stage 1 of MaskFuser: masked cross-modal pretraining, on frames rendered in the training loop.

    python -m experiments.pretrain                      # cpu preset
    python -m experiments.pretrain --config tiny --steps 4 --out_dir runs/tiny_pretrain

See `python -m experiments.pretrain --help` and mfjax/train/cli.py.
"""

from mfjax.train.cli import main

if __name__ == "__main__":
  main("pretrain", prog="python -m experiments.pretrain")
