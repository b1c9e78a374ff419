"""A user shader program: toon shading in three bands (used by scenes/toon.toml)."""
import drjit as dr

from raster.shade import incident


def toon(frag, mat, lights):
    """k_d times n.l quantized to the bands 0.2, 0.6, 1.0 for every light; no highlight."""
    out = dr.zeros(type(frag.position), dr.width(frag.depth))
    for l, E in incident(frag, lights):
        n_l = dr.maximum(dr.dot(frag.normal, l), 0.0)
        band = dr.select(n_l > 0.8, 1.0, dr.select(n_l > 0.3, 0.6, 0.2))
        out += mat.kd * band
    return out
