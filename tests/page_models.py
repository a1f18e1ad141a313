"""Small labelled dual models with known geometry, for the touch page's look-inside tests."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

DATA = Path(os.environ.get("PALPATE_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
#: The real CT heart: MM-WHS 2017 case 1002's labels, all seven of them.
CT_LABELS = DATA / "mmwhs" / "ct_train_1002_label.nii.gz"
MMWHS_LABELS = [205, 420, 500, 550, 600, 820, 850]
#: Typical CT numbers of the MM-WHS structures (HU): myocardium, contrast-filled pools and vessels.
HU = {205: 120, 420: 320, 500: 340, 550: 300, 600: 310, 820: 360, 850: 330}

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


def synthetic_ct(labels_path: Path, out: Path, *, seed: int = 0) -> Path:
    """A CT-like int16 image on the grid of ``labels_path`` (its header): each label's HU, the rest
    soft tissue (-60 HU), Gaussian noise (25 HU).  MM-WHS 1002 comes without its image here."""
    import nibabel as nib

    labels = nib.load(str(labels_path))
    values = np.asarray(labels.dataobj)
    rng = np.random.default_rng(seed)
    hu = np.full(values.shape, -60.0, dtype=np.float32)
    for label, value in HU.items():
        hu[values == label] = value
    hu += rng.normal(0.0, 25.0, size=hu.shape).astype(np.float32)
    image = nib.Nifti1Image(np.clip(hu, -1024, 3071).astype(np.int16), labels.affine, labels.header)
    image.set_data_dtype(np.int16)
    nib.save(image, str(out))
    return out
