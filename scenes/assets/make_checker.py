"""Write assets/checker.png: a 32 x 32 checkerboard, one texel per square (run from scenes/)."""
import numpy as np
import OpenImageIO as oiio

n = 32
board = ((np.arange(n)[:, None] + np.arange(n)[None, :]) % 2).astype(np.uint8) * 255
rgb = np.repeat(board[..., None], 3, axis=2)
out = oiio.ImageOutput.create("assets/checker.png")
out.open("assets/checker.png", oiio.ImageSpec(n, n, 3, oiio.UINT8))
out.write_image(rgb)
out.close()
