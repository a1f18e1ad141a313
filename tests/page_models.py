"""Small labelled dual models with known geometry, for the touch page's look-inside tests."""

from __future__ import annotations

import functools

import numpy as np

#: The nested ball: outer radius, inner radius (the "blood pool"), voxel size, metres.
OUTER_R, INNER_R, VOXEL = 0.012, 0.007, 0.001
#: Its structures: a wall around a pool, and a "vessel" stub on top.
WALL, POOL, VESSEL = 1, 2, 3
STRUCTURES = [{"label": WALL, "name": "wall", "color": [200, 60, 60]},
              {"label": POOL, "name": "pool", "color": [60, 60, 220]},
              {"label": VESSEL, "name": "vessel", "color": [230, 200, 60]}]


@functools.lru_cache(maxsize=2)
def nested_ball(particles: int = 300):
    """A ball of radius OUTER_R (label WALL) holding a ball of radius INNER_R (label POOL), with a
    cylinder (label VESSEL, radius 4 mm) standing on its top; centred on the origin, 1 mm voxels.

    The surface is the outside only: the pool has no faces, the wall and the vessel do."""
    from dual_model_builder.pipeline import build_dual_model
    from dual_model_builder.volume import Volume

    n = 34
    ijk = np.indices((n, n, n)).reshape(3, -1).T
    origin = -np.full(3, (n - 1) / 2 * VOXEL)
    centres = origin + ijk * VOXEL
    radius = np.linalg.norm(centres, axis=1)
    labels = np.zeros(n ** 3, np.int32)
    labels[radius <= OUTER_R] = WALL
    labels[radius <= INNER_R] = POOL
    stub = (np.hypot(centres[:, 0], centres[:, 1]) <= 0.004) & (centres[:, 2] > OUTER_R - 0.002) \
        & (centres[:, 2] < OUTER_R + 0.004)
    labels[stub & (labels == 0)] = VESSEL
    label_map = labels.reshape(n, n, n)
    volume = Volume(mask=label_map > 0, spacing=np.full(3, VOXEL), origin=origin, direction=np.eye(3),
                    source="nested ball", labels=(WALL, POOL, VESSEL), label_map=label_map,
                    structures=[dict(s) for s in STRUCTURES])
    return build_dual_model(volume, particles=particles)
