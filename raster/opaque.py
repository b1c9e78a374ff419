"""Scene values as kernel parameters.

Below the lights and the backend in the stack, so both use this one function; Dr.Jit is imported
when it runs, so that reading a scene file (scene -> lights) does not start Dr.Jit.
"""
from __future__ import annotations


def parameter(V, *values):
    """Scene values (a camera's matrix, a light's position, a material's colour) as kernel parameters:
    ``V`` (Float, Array3f, ...) of width 1 whose values Dr.Jit passes to the kernel, not compiles in.

    Dr.Jit compiles a Python number in as a literal, and a kernel differs from another by its
    literals: a moved camera or light, a new k_d, then compiled the vertex and shading kernels anew
    (24 and 60 ms at 256^2, against a 3 ms frame). Opaque values keep one kernel for every value.
    """
    import drjit as dr
    if dr.depth_v(V) > 1:
        return V(*[dr.opaque(dr.value_t(V), float(v)) for v in values])
    return dr.opaque(V, float(values[0]))
