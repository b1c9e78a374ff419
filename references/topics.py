"""The lecture's topics, which every check names in its ``[check] topics`` (references/tables.py):
id -> human name, in the lecture's order. A check names the topics its verdict depends on (a
mistake in that stage of the pipeline can fail it); every topic is named by at least one check
(tests/test_new_checks.py)."""
from __future__ import annotations

TOPICS: dict[str, str] = {
    "transforms": "transforms and the camera",
    "coverage": "coverage and antialiasing",
    "zbuffer": "the z-buffer",
    "perspective": "perspective-correct interpolation",
    "diffuse": "diffuse and the falloff",
    "specular": "the specular term",
    "frequencies": "the three shading frequencies",
    "normals": "vertex normals",
    "texture": "texture mapping",
    "filtering": "texture filtering and mip-maps",
    "ambient": "ambient light",
}
