"""Write the checkerboard textures (run from scenes/):

    python assets/make_checker.py                  # assets/checker.png: 32 x 32, one texel per square
    python assets/make_checker.py 1024 2 assets/checker_horizon.png   # 1024 x 1024, 2-texel squares
    python assets/make_checker.py 512 1 assets/checker_fine.png       # 512 x 512, one texel per square
"""
import sys

import numpy as np
import OpenImageIO as oiio

n, square, path = (int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]) if len(sys.argv) > 3 else (32, 1, "assets/checker.png")
board = (((np.arange(n)[:, None] // square) + (np.arange(n)[None, :] // square)) % 2).astype(np.uint8) * 255
rgb = np.repeat(board[..., None], 3, axis=2)
out = oiio.ImageOutput.create(path)
out.open(path, oiio.ImageSpec(n, n, 3, oiio.UINT8))
out.write_image(rgb)
out.close()
