"""Write the tiled quad of the clipping-and-wrap check (run from scenes/):

    python assets/make_tile.py            # assets/tile.obj: one 2 x 2 quad, UVs from -0.5 to 1.5

Two triangles in the z = 0 plane facing +z, with vertex normals (0, 0, 1) written as vn lines, and
texture coordinates that run past [0, 1] on both axes, so that a texture's wrap mode decides what
a third of the quad shows.
"""
rows = ["# made by scenes/assets/make_tile.py",
        "v -1 -1 0", "v 1 -1 0", "v 1 1 0", "v -1 1 0",
        "vt -0.5 -0.5", "vt 1.5 -0.5", "vt 1.5 1.5", "vt -0.5 1.5",
        "vn 0 0 1",
        "f 1/1/1 2/2/1 3/3/1", "f 1/1/1 3/3/1 4/4/1"]
with open("assets/tile.obj", "w") as f:
    f.write("\n".join(rows) + "\n")
