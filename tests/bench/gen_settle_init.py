#!/usr/bin/env python3
"""The initial state of the settle benchmark, for levee and for the peer programs alike.

    python3 tests/bench/gen_settle_init.py DIR

writes DIR/settle_init.csv (header `id,x,y,z,d`, SI units; `levee bench dem --init`) and
DIR/settle_init.data (a LIGGGHTS/LAMMPS `read_data` file, atom_style granular: id type
diameter density x y z). Pure Python and deterministic: Python's Mersenne Twister with a fixed
integer seed gives every program the same bits.

The benchmark: 22,303 spheres with diameters uniform in [4, 6] mm, density 2650 kg/m^3, in a
0.53 x 0.05 x 0.25 m box (walls at x = 0 and 0.53 m and a floor at z = 0, periodic in y), at
rest on a lattice of 84 x 7 columns whose layers stand 6.4 mm apart from z = 3.5 mm up; each
site is moved by up to 0.15 mm in x and y so that the columns do not stay stacked.
"""
import math
import os
import random
import sys

COUNT = 22303
BOX = (0.53, 0.05, 0.25)
D_RANGE = (0.004, 0.006)
DENSITY = 2650.0
COLUMNS = (84, 7)
LAYER = 0.0064
FIRST_LAYER = 0.0035
JITTER = 0.00015
SEED = 20240611
# height of the peers' simulation box (open at the top, above the 0.25 m of the lattice's box)
PEER_TOP = 0.30


def lattice():
    """The spheres as (x, y, z, d), layer by layer, rows along x within a layer. Each site
    draws its x jitter, its y jitter and its diameter, in that order."""
    rng = random.Random(SEED)
    nx, ny = COLUMNS
    dx, dy = BOX[0] / nx, BOX[1] / ny
    spheres = []
    layer = 0
    while len(spheres) < COUNT:
        z = FIRST_LAYER + layer * LAYER
        for j in range(ny):
            for i in range(nx):
                if len(spheres) == COUNT:
                    break
                x = (i + 0.5) * dx + rng.uniform(-JITTER, JITTER)
                y = (j + 0.5) * dy + rng.uniform(-JITTER, JITTER)
                spheres.append((x, y, z, rng.uniform(*D_RANGE)))
        layer += 1
    # no two spheres touch: along x and y the jitter cannot close a gap, and layers are not
    # jittered in z
    d_max = D_RANGE[1]
    gaps = (dx - 2 * JITTER - d_max, dy - 2 * JITTER - d_max, LAYER - d_max)
    assert min(gaps) > 0, gaps
    assert z + d_max / 2 < BOX[2], "the lattice does not fit in the box"
    for x, _, z, d in spheres:
        assert d / 2 < x < BOX[0] - d / 2 and d / 2 <= z
    return spheres


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else "."
    os.makedirs(out, exist_ok=True)
    spheres = lattice()
    with open(os.path.join(out, "settle_init.csv"), "w") as f:
        f.write("id,x,y,z,d\n")
        for n, (x, y, z, d) in enumerate(spheres, 1):
            f.write(f"{n},{x:.9e},{y:.9e},{z:.9e},{d:.9e}\n")
    with open(os.path.join(out, "settle_init.data"), "w") as f:
        f.write("settle benchmark initial lattice (gen_settle_init.py, seed %d)\n\n" % SEED)
        f.write(f"{len(spheres)} atoms\n1 atom types\n\n")
        f.write(f"0.0 {BOX[0]} xlo xhi\n0.0 {BOX[1]} ylo yhi\n0.0 {PEER_TOP} zlo zhi\n\n")
        f.write("Atoms\n\n")
        for n, (x, y, z, d) in enumerate(spheres, 1):
            f.write(f"{n} 1 {d:.9e} {DENSITY} {x:.9e} {y:.9e} {z:.9e}\n")
    volume = sum(math.pi / 6 * d**3 for (_, _, _, d) in spheres)
    top = max(z + d / 2 for (_, _, z, d) in spheres)
    print(
        f"N={len(spheres)} solid_volume={volume:.6e} m^3 total_mass={DENSITY * volume:.4f} kg "
        f"top={top:.4f} m bed_height_at_phi0.6={volume / (BOX[0] * BOX[1]) / 0.6:.4f} m"
    )


if __name__ == "__main__":
    main()
