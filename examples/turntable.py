"""A turntable of Spot with a wobbling vertex shader, shown with matplotlib.

    .venv/bin/python examples/turntable.py [--frames 8] [--size 256] [--out turntable.png]

Each frame turns the cow 360/frames degrees and advances the vertex shader's time (wobble.py: a
wave along the normals, and an attribute the fragment shader tints with). The library in use:
load_scene from a dict, render, Image.preview.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import raster

HERE = Path(__file__).resolve().parent


def scene(size: int):
    return raster.load_scene({
        "camera": {"eye": [2.5, 1.0, -2.0], "target": [0.0, 0.1, 0.15], "fov": 38.0},
        "film": {"width": size, "height": size},
        "render": {"spp": 4, "vertex_shader": "wobble:wobble", "shader": "wobble:tinted"},
        "lights": [{"type": "point", "position": [3.0, 4.0, -1.0], "intensity": [30.0, 30.0, 30.0]},
                   {"type": "ambient", "intensity": [0.1, 0.1, 0.1]}],
        "objects": [{"mesh": "../scenes/assets/spot_triangulated.obj",
                     "material": {"texture": "../scenes/assets/spot_texture.png", "ks": 0.25, "p": 64.0}}],
    }, base=HERE)


def frames(n: int = 8, size: int = 256):
    """n frames of the turntable, as rendered Images."""
    sc = scene(size)
    out = []
    for k in range(n):
        sc.objects[0].rotate = (0.0, 360.0 * k / n, 0.0)
        sc.render.time = 2.0 * math.pi * k / n
        out.append(raster.render(sc))
    return out


def no_display() -> str | None:
    """Why plt.show() would show nothing here (matplotlib fell back to a file-only backend, as it
    does without a display), or None."""
    import matplotlib
    import matplotlib.pyplot  # noqa: F401  (it picks the backend)
    backend = matplotlib.get_backend().lower()
    try:
        from matplotlib.backends import BackendFilter, backend_registry
        files_only = backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE)
    except ImportError:          # matplotlib < 3.9
        files_only = ["agg", "cairo", "pdf", "pgf", "ps", "svg", "template"]
    return f"matplotlib's backend is {backend!r}" if backend in files_only else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--out", type=Path, default=None, help="write the contact sheet here instead of showing it")
    a = ap.parse_args(argv)
    import matplotlib
    if a.out is not None:
        matplotlib.use("Agg")
    elif why := no_display():       # before the frames render: plt.show() would show nothing
        print(f"examples/turntable.py: no display to show the turntable on ({why}); "
              f"write it to a file with --out turntable.png", file=sys.stderr)
        return 2
    import matplotlib.pyplot as plt
    imgs = frames(a.frames, a.size)
    cols = min(4, len(imgs))
    rows = math.ceil(len(imgs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 3 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, img, k in zip(axes.flat, imgs, range(len(imgs))):
        ax.imshow(img.preview())
        ax.set_title(f"{360 * k // len(imgs)} deg", fontsize=9)
    fig.tight_layout()
    if a.out is not None:
        fig.savefig(a.out, dpi=80)
        print(f"wrote {a.out}")
    else:
        plt.show()
    return 0


if __name__ == "__main__":
    sys.exit(main())
