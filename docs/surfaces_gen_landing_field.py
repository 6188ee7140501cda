"""Generator of mav_ssl/sim/data/scenarios/landing_field_surfaces.toml (seeded; the TOML it writes is the source of truth).

Run from the repository root: python docs/surfaces_gen_landing_field.py [out.toml]
"""
import sys

import numpy as np

SEED = 20101
rng = np.random.default_rng(SEED)
T = "../textures/"

# ground surfaces: (texture, scale, tint) families; the tint is jittered per instance
LAWN = ("grass.png", 0.005, (0.55, 0.95, 0.65))
DRY = ("grass.png", 0.005, (0.50, 0.86, 0.88))      # yellowed, dry grass
LUSH = ("grass.png", 0.005, (0.45, 0.82, 0.52))     # darker, lusher grass
GRAVEL = ("gravel.png", 0.004, (0.74, 0.83, 0.95))  # grey-brown gravel paths / yard
PAVING = ("brick.png", 0.005, (0.86, 0.86, 0.88))   # paving slabs / brick-paved patio, laid flat
SOIL = ("aerial_town.jpg", 0.0015, (0.62, 0.74, 0.86))  # mottled bare soil / rubble / leaf litter
SHADE = 0.55  # tree and building shadows: the same surface, darker

# obstacles: (kind, texture, scale, tint, height range, size range)
OBST = [
    ("wall", "brick.png", 0.006, (0.55, 0.66, 1.05)),     # red brick walls, planters, chimneys
    ("wall", "brick.png", 0.007, (0.72, 0.74, 0.80)),     # grey block walls (overlap: grey paving)
    ("hedge", "grass.png", 0.0035, (0.36, 0.66, 0.42)),    # hedges (overlap: lush / shaded lawn)
    ("bush", "grass.png", 0.0035, (0.36, 0.64, 0.44)),     # shrubs (cylinders)
    ("stone", "gravel.png", 0.003, (0.86, 0.86, 0.86)),   # concrete / stone blocks, gravel roofs (overlap: gravel)
    ("crate", "table_wood.jpg", 0.004, (0.85, 0.95, 1.05)),  # wooden crates, pallets, sheds
    ("vehicle", "facade.jpg", 0.006, (1.0, 1.0, 1.0)),    # cars, containers, sheds
    ("vehicle", "graffiti.jpg", 0.004, (1.0, 1.0, 1.0)),
    ("bin", "graffiti.jpg", 0.004, (1.0, 1.0, 1.0)),      # bins, posts (cylinders)
    ("bin", "facade.jpg", 0.006, (1.0, 1.0, 1.0)),
]
COUNTS = [5, 4, 5, 5, 5, 5, 3, 3, 4, 4]  # per half: every family several times in each

N_MIN, N_MAX, E_MIN, E_MAX = -25.0, 25.0, -13.0, 13.0


def jitter(tint, s=0.06):
    return [round(float(t * rng.uniform(1 - s, 1 + s)), 2) for t in tint]


def fmt(x):
    return f"{x:.2f}"


out = []
w = out.append
w("# landing_field_surfaces — a drone's landing field seen by its downward camera from 3-8 m, for the")
w("# traversable-surface classifier (Low & Manzanera 2010 on a MAV; see docs/surfaces.md).")
w("#")
w("# Ground (all of it safe to land on): lawn (grass, green) with stretches of dry and of lush grass,")
w("# gravel paths and a gravel yard, paved patios (brick photograph laid flat, grey), mottled ground")
w("# cover (the aerial photograph at 1.5 mm/px, mirror-tiled: a fine repeating mottle), and tree and")
w("# building shadows (patches of the same surfaces at 55 % brightness). Ground instances of one kind")
w("# vary by +-3 % in tint, obstacles by +-6 %. Obstacles: red and grey brick walls and planters, hedges")
w("# and shrubs (grass photograph, darker green, finer), concrete/stone blocks (gravel photograph,")
w("# grey), wooden crates and sheds, vehicles/containers and bins (facade, graffiti photographs).")
w("# Several obstacle families share a texture with a ground surface (grey brick walls ~ paving,")
w("# hedges ~ lush or shaded lawn, stone blocks ~ gravel) at a different scale and tint, so")
w("# appearance alone is ambiguous for some superpixels.")
w("# Each half of the field (north < -1 m: training images, north > 1 m: test images) has the same")
w("# recipe (same surface kinds and obstacle families, several instances of each), drawn separately.")
w("# Generator: docs/surfaces_gen_landing_field.py (not part of the package).")
w(f"# Generated once with a seeded script (numpy default_rng({SEED})); this file is the source of truth.")
w('name = "landing_field_surfaces"')
w('description = "lawn, dry grass, gravel, paving, soil and shadows; walls, hedges, shrubs, blocks, crates, vehicles, bins 0.3-2.4 m: ground/obstacle classification from 3-8 m"')
w("")
w("[ground]")
w(f'texture = "{T}{LAWN[0]}"')
w(f"scale_m_px = {LAWN[1]}")
w(f"tint_bgr = {list(LAWN[2])}")
w("")
w("[lighting]")
w("gain = 1.0")
w("ambient = 0.45")
w("sun_elevation_deg = 50.0")
w("sun_azimuth_deg = 135.0")
w("noise_std = 2.0")
w("background_bgr = [200, 180, 160]")


def patch(fam, n0, n1, e0, e1, shade=1.0):
    tex, sc, tint = fam
    # one material per kind on the site: ground instances vary less (±3 %) than obstacles (±6 %)
    t = [round(x * shade, 2) for x in jitter(tint, 0.03)]
    w("")
    w("[[patches]]")
    w(f'texture = "{T}{tex}"')
    w(f"scale_m_px = {sc}")
    w(f"north_m = [{fmt(n0)}, {fmt(n1)}]")
    w(f"east_m = [{fmt(e0)}, {fmt(e1)}]")
    w(f"tint_bgr = {t}")


# per half (train: north < 0, test: north > 0) the same recipe, different draws
rects = []
for sgn in (-1, 1):
    lo, hi = (N_MIN, -1.0) if sgn < 0 else (1.0, N_MAX)

    def rnd_rect(wmin, wmax, hmin, hmax):
        wn, we = rng.uniform(wmin, wmax), rng.uniform(hmin, hmax)
        n0 = rng.uniform(lo, hi - wn)
        e0 = rng.uniform(E_MIN, E_MAX - we)
        return n0, n0 + wn, e0, e0 + we

    for _ in range(4):
        patch(DRY, *rnd_rect(3, 8, 3, 8))
    for _ in range(3):
        patch(LUSH, *rnd_rect(3, 7, 3, 7))
    for _ in range(3):
        patch(SOIL, *rnd_rect(2, 4, 2, 4))
    # a gravel path along north and one along east, a gravel yard
    e0 = rng.uniform(E_MIN + 2, E_MAX - 4)
    patch(GRAVEL, lo, hi, e0, e0 + rng.uniform(1.2, 2.0))
    n0 = rng.uniform(lo + 2, hi - 4)
    patch(GRAVEL, n0, n0 + rng.uniform(1.2, 2.0), E_MIN, E_MAX)
    patch(GRAVEL, *rnd_rect(4, 7, 4, 7))
    for _ in range(4):
        patch(PAVING, *rnd_rect(2, 4, 2, 4))
    # shadows last: they darken whatever surface they fall on (drawn as the dominant surface there)
    for fam in (LAWN, LAWN, LAWN, GRAVEL, GRAVEL, PAVING, DRY):
        patch(fam, *rnd_rect(2.5, 5, 2.5, 5), shade=SHADE)

# obstacles
placed = []  # (north, east, radius)
n_obst = 0
for sgn in (-1, 1):
    kinds = rng.permutation(np.repeat(np.arange(len(OBST)), COUNTS))
    ki = 0
    lo, hi = (N_MIN + 1, -1.5) if sgn < 0 else (1.5, N_MAX - 1)
    count = 0
    tries = 0
    while count < len(kinds) and tries < 5000:
        tries += 1
        kind, tex, sc, tint = OBST[kinds[ki]]
        cyl = kind in ("bush", "bin")
        if kind == "wall":
            size = [rng.uniform(1.5, 4.0), rng.uniform(0.25, 0.5)] if rng.random() < 0.6 else [rng.uniform(0.8, 1.8), rng.uniform(0.8, 1.5)]
            h = rng.uniform(0.4, 2.0)
        elif kind == "hedge":
            size = [rng.uniform(2.0, 5.0), rng.uniform(0.7, 1.3)]
            h = rng.uniform(0.6, 1.6)
        elif kind == "stone":
            size = [rng.uniform(0.6, 2.2), rng.uniform(0.6, 2.0)]
            h = rng.uniform(0.3, 1.8)
        elif kind == "crate":
            size = [rng.uniform(0.8, 2.5), rng.uniform(0.8, 2.0)]
            h = rng.uniform(0.4, 2.2)
        elif kind == "vehicle":
            size = [rng.uniform(3.5, 4.8), rng.uniform(1.6, 2.2)]
            h = rng.uniform(1.3, 2.4)
        elif kind == "bush":
            r = rng.uniform(0.4, 1.0)
            h = rng.uniform(0.5, 1.6)
        else:  # bin
            r = rng.uniform(0.25, 0.45)
            h = rng.uniform(0.8, 1.3)
        rad = r if cyl else 0.5 * np.hypot(*size)
        n = rng.uniform(lo, hi)
        e = rng.uniform(E_MIN + 1, E_MAX - 1)
        if any(np.hypot(n - pn, e - pe) < rad + pr + 0.3 for pn, pe, pr in placed):
            continue  # same family, another place
        placed.append((n, e, rad))
        ki += 1
        count += 1
        w("")
        w("[[obstacles]]")
        w(f'type = "{"cylinder" if cyl else "box"}"')
        w(f"north_m = {fmt(n)}")
        w(f"east_m = {fmt(e)}")
        if cyl:
            w(f"radius_m = {fmt(r)}")
        else:
            w(f"size_m = [{fmt(size[0])}, {fmt(size[1])}]")
        w(f"height_m = {fmt(h)}")
        if not cyl:
            w(f"yaw_deg = {rng.uniform(-90, 90):.1f}")
        w(f'texture = "{T}{tex}"')
        w(f"scale_m_px = {sc}")
        w(f"tint_bgr = {jitter(tint)}")

open(sys.argv[1] if len(sys.argv) > 1 else "mav_ssl/sim/data/scenarios/landing_field_surfaces.toml", "w").write("\n".join(out) + "\n")
print(len(placed), "obstacles", file=sys.stderr)
