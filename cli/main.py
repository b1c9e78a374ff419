"""raster: render scene files with the lecture's rasterization pipeline."""
from __future__ import annotations

import sys
from pathlib import Path

import click

import raster
from raster.errors import RasterError

SCENE = click.Path(dir_okay=False, path_type=Path)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(raster.__version__, prog_name="raster")
def app():
    """A physically-checked rasterizer: the shading lecture's pipeline in Dr.Jit.

    Scene files are TOML (see README.md, "Scene files"). Every command exits with
    code 2 and a one-line message on bad input.
    """


@app.command()
@click.argument("scene", type=SCENE)
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Output image: .exr (linear float32 R,G,B,A,Z [+AOVs]) or .png (8-bit sRGB preview). "
                   "[default: SCENE's name + .exr, in the current folder]")
@click.option("--width", type=int, help="Film width in pixels (overrides [film] width).")
@click.option("--height", type=int, help="Film height in pixels (overrides [film] height).")
@click.option("--spp", type=int, help="Samples per pixel: 1, 2, 4, 8, 16 or a square (overrides [render] spp).")
@click.option("--shading", help="flat | gouraud | phong (overrides [render] shading).")
@click.option("--backend", help="llvm (CPU) | cuda (GPU) (overrides [render] backend).")
@click.option("--precision", help="single | double: Float32 or Float64 geometry and shading.")
@click.option("--aov", "aovs", default="", metavar="LIST",
              help="Extra EXR channels, comma-separated: position (P.X,P.Y,P.Z), normal (N.X,N.Y,N.Z), uv (uv.U,uv.V), "
                   "triangle (index + 1, 0 where empty); point samples at the pixel centre.")
def render(scene, output, width, height, spp, shading, backend, precision, aovs):
    """Render SCENE to an image.

    The last line printed gives the output path, its size and the time, split into
    Dr.Jit's kernel compilation (JIT, cached on disk after the first run) and the rest.

    \b
    Examples:
      raster render scenes/default.toml
      raster render scenes/default.toml -o preview.png --spp 16 --width 1024 --height 1024
    """
    from raster import image, pipeline
    from raster import scene as scene_mod

    sc = scene_mod.load(scene)
    scene_mod.override(sc, width=width, height=height, spp=spp, shading=shading, backend=backend,
                       precision=precision)
    aov_list = tuple(a.strip() for a in aovs.split(",") if a.strip())
    out = output or Path(sc.name + ".exr")
    if out.suffix.lower() not in (".exr", ".png"):
        raise RasterError(f"cannot write {out.suffix or 'files without an extension'}: use .exr or .png", str(out))
    img = pipeline.render(sc, aovs=aov_list)
    image.write(out, img)
    st = img.stats
    click.echo(f"wrote {out} ({sc.film.width}x{sc.film.height}, {sc.render.spp} spp, "
               f"{st['triangles']:,} triangles): render {st['total_s']:.3f} s = "
               f"compile {st['compile_s']:.3f} s + run {st['run_s']:.3f} s")


@app.command()
@click.argument("scene", type=SCENE)
@click.option("--aov", "aovs", default="", metavar="LIST", help="AOVs the render would be asked for (as for render).")
def info(scene, aovs):
    """Print what rendering SCENE will simulate, and why.

    Each effect of the pipeline (light types, ambient, diffuse and specular terms,
    texture fetches, shading frequencies, culling, antialiasing, AOVs) is listed as
    simulated or not, with the object or light that calls for it. What is not listed
    as simulated is not traced into the kernels at all.
    """
    from raster import effects, geometry
    from raster import scene as scene_mod

    sc = scene_mod.load(scene)
    aov_list = tuple(a.strip() for a in aovs.split(",") if a.strip())
    meshes = [geometry.object_mesh(o) for o in sc.objects]
    tris = sum(len(m.faces) for m in meshes)
    click.echo(f"{scene}: {len(sc.objects)} object(s), {tris:,} triangles, {len(sc.lights)} light(s), "
               f"{sc.film.width}x{sc.film.height} at {sc.render.spp} spp, shader {sc.render.shader}, "
               f"backend {sc.render.backend} ({sc.render.precision} precision)")
    fx = effects.analyse(sc, aov_list)
    width = max(len(e.name) for e in fx.values())
    for title, on in (("simulated:", True), ("not simulated:", False)):
        rows = [e for e in fx.values() if e.on == on]
        if rows:
            click.echo(title)
            for e in rows:
                click.echo(f"  {e.name:<{width}}  {e.why}")


def main(argv=None) -> int:
    """Entry point: user errors become one line on stderr and exit code 2, never a traceback."""
    try:
        code = app.main(args=argv, prog_name="raster", standalone_mode=False)
    except RasterError as e:
        click.echo(f"raster: error: {e}", err=True)
        return 2
    except click.UsageError as e:
        where = e.ctx.command_path if e.ctx else "raster"
        click.echo(f"{where}: error: {e.format_message()} (see '{where} --help')", err=True)
        return 2
    except click.ClickException as e:
        click.echo(f"raster: error: {e.format_message()}", err=True)
        return 2
    except click.Abort:
        click.echo("raster: interrupted", err=True)
        return 130
    return code if isinstance(code, int) else 0


def run() -> None:
    """Console-script entry point."""
    sys.exit(main())


if __name__ == "__main__":
    run()
