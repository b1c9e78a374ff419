"""Write the mosaic texture of the magnified-texture check (run from scenes/):

    python assets/make_mosaic.py          # assets/mosaic.png: 8 x 8 texels, 8-bit sRGB

Each texel's R, G, B are sRGB codes drawn from 48..207 (a fixed seed): mid-tones, where a missing
sRGB decode changes the radiance by a factor of 1.5 to 3 (codes 0 and 255 decode to themselves), and
neighbouring texels differ, so that nearest and bilinear filtering differ all over a magnified texel.
"""
import numpy as np
import OpenImageIO as oiio

n, path = 8, "assets/mosaic.png"
rgb = np.random.default_rng(35).integers(48, 208, size=(n, n, 3)).astype(np.uint8)
out = oiio.ImageOutput.create(path)
out.open(path, oiio.ImageSpec(n, n, 3, oiio.UINT8))
out.write_image(rgb)
out.close()
