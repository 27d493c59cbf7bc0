"""Pictures of the model's geometry and masking (matplotlib, Agg backend)."""

from mfjax.viz.model import plot_masking, plot_mbt_geometry

__all__ = ["plot_masking", "plot_mbt_geometry"]
