"""A vertex shader: every vertex moves along its normal by a travelling wave (raster.vertex.Vertex)."""
import drjit as dr


def wobble(v):
    """Displace by 0.03 sin(12 y - 4 t) along the normal, and tint by the displacement (an attribute
    the fragment shader reads interpolated)."""
    # the time as a kernel parameter, not a literal: every frame runs the kernel compiled for the first
    t = dr.opaque(dr.value_t(v.position), v.time)
    wave = dr.sin(12.0 * v.position.y - 4.0 * t)
    v.position = v.position + v.normal * (0.03 * wave)
    v.attributes["wave"] = wave
    return v


def tinted(frag, mat, lights):
    """Blinn-Phong, with k_d warmed where the wave pushes out and cooled where it pulls in."""
    from raster.shade import Material, blinn_phong
    w = frag.attributes["wave"]
    V = type(frag.position)
    kd = mat.kd * (V(1.0, 1.0, 1.0) + V(0.25, 0.0, -0.25) * w)
    return blinn_phong(frag, Material(mat.ka, kd, mat.ks, mat.p, mat.diffuse, mat.specular, mat.exponent), lights)
