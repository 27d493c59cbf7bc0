"""Hand count of forward FLOPs per sample, part by part, from a preset's shapes (no JAX, no compile).

    python -m experiments.flop_estimate                    # cpu_2026a, cpu, cpu_lowres, tiny
    python -m experiments.flop_estimate --configs paper
    python -m experiments.flop_estimate --configs cpu --set model.token_dim=128

Counts 2 x multiply-adds of every convolution (the dense block-diagonal form
of the grouped ones), Dense layer and attention product of the MaskFuser
graph that pretraining runs (the MAE decoder included; the ViT over all
tokens, as in imitation). Norms, activations, resizes and gathers are left
out, so it is a lower bound for sizing presets on a busy machine;
`experiments.bench_model` gives the FLOPs XLA counts.
"""
from __future__ import annotations

import argparse

from mfjax.configs import get_config

from . import config_flags


def dense(n: int, i: int, o: int) -> int:
  """A Dense layer i -> o on n tokens."""
  return 2 * n * i * o


def conv(px: int, k: int, i: int, o: int) -> int:
  """A k x k convolution i -> o channels with px output pixels."""
  return 2 * px * k * k * i * o


def tlayer(L: int, M: int, d: int, r: float, cross: bool = False) -> int:
  """A pre-LN transformer layer of width d: L queries attend to M keys (M = L for self-attention), MLP ratio r."""
  f = dense(L, d, d) * 2 + dense(M, d, d) * 2  # query and output; key and value
  f += 2 * 2 * L * M * d  # q k^T and a v
  return f + dense(L, d, int(r * d)) + dense(L, int(r * d), d)


def estimate(c) -> dict[str, float]:
  """{part: forward FLOPs per sample} of config `c` (see the module docstring)."""
  m, cam, lid = c.model, c.camera, c.lidar
  out = {}
  def trunk(h, w, cin):
    f = conv(h*w//4, 3, cin, m.stem_width); h, w, ci = h//2, w//2, m.stem_width
    for s in range(2):
      wd = m.stage_widths[s]
      for b in range(m.stage_depths[s]):
        st = 2 if b == 0 else 1
        f += conv(h*w, 1, ci, wd); h2, w2 = h//st, w//st
        f += conv(h2*w2, 3, wd, wd)  # dense block-diagonal form
        f += conv(h2*w2, 1, wd, wd)
        if b == 0: f += conv(h2*w2, 1, ci, wd)
        h, w, ci = h2, w2, wd
    return f + conv(h*w, 1, ci, m.feature_dim)
  out["trunks"] = trunk(cam.height, cam.width, 3) + trunk(lid.bev_size, lid.bev_size, 2)
  mbt = 0
  for s in range(2):
    h, w = cam.height // 2**(s+2), cam.width // 2**(s+2); S = lid.bev_size // 2**(s+2); d = m.mbt_dim
    wp, R = m.mbt_polar_columns[s], m.mbt_depth_bins[s]; g = m.mbt_fusion_grid[s] or S
    ci = m.stage_widths[s]
    f = dense(h*w, ci, d) + m.mbt_column_layers * w * tlayer(h, h, d, m.mlp_ratio, False)
    f += m.mbt_decoder_layers * wp * tlayer(R, h, d, m.mlp_ratio, True)
    f += dense(S*S, ci, d) + m.mbt_fusion_layers * tlayer(2*g*g, 2*g*g, d, m.mlp_ratio, False)
    f += dense(S*S, d, ci) + wp * tlayer(h, R, d, m.mlp_ratio, True) + dense(h*w, d, ci)
    mbt += f
  out["MBT"] = mbt
  px = m.token_px
  ih, iw = cam.height // px, cam.width // px; bh = lid.bev_size // px; N = ih*iw + bh*bh; D = m.token_dim
  out["tokens+ViT"] = dense(N, m.feature_dim * m.patch_size**2, D) + m.vit_layers * tlayer(N, N, D, m.mlp_ratio, False)
  def decoder(h, w, oh, ow, oc):
    C = m.head_channels; f = dense(h*w, D, C)
    while h*2 <= oh and w*2 <= ow: h, w = h*2, w*2; f += conv(h*w, 3, C, C)
    return f + conv(oh*ow, 3, C, C) + conv(oh*ow, 1, C, oc)
  oh, ow = cam.height // m.perception_stride, cam.width // m.perception_stride; s = m.bev_label_size
  out["image heads"] = decoder(ih, iw, oh, ow, 1) + decoder(ih, iw, oh, ow, m.num_semantic_classes)
  out["BEV heads"] = decoder(bh, bh, s, s, m.head_channels) + 3*conv(s*s, 3, m.head_channels, m.head_channels)
  Dd = m.decoder_dim
  out["MAE decoder (pretraining)"] = dense(N, D, Dd) + m.decoder_layers * tlayer(N, N, Dd, m.mlp_ratio, False) + \
      dense(N, Dd, Dd) + dense(ih*iw, Dd, px*px*3) + dense(bh*bh, Dd, px*px*2) + dense(N, Dd, D)
  return out
def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_configs(parser, "cpu_2026a,cpu,cpu_lowres,tiny")
  config_flags.add_set(parser, "model.token_dim=128", "overrides of every config")
  args = parser.parse_args(argv)
  for name in args.configs.split(","):
    parts = estimate(get_config(name, overrides=args.set))
    total = sum(parts.values())
    print(f"{name}: {total / 1e9:.3f} GFLOP per sample forward; " + ", ".join(f"{k} {v / 1e6:.0f} M" for k, v in parts.items()))


if __name__ == "__main__":
  main()
