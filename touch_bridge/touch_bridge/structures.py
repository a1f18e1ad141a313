"""Structures of a dual model (format 2 labels), for the Rerun view, the touch page and its picks.

The page draws each structure as its own mesh (shown, hidden, see-through), so every
triangle belongs to one structure: :func:`face_structures` decides which, here, once, and the
page and the bridge's picks both use that answer.  A model without labels has one structure,
:data:`UNLABELLED`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["NO_STRUCTURE", "UNLABELLED", "UNLABELLED_RGB", "face_structures", "label_indices",
           "structure_colours", "structure_legend", "structure_table"]

#: Colour of a vertex whose label the structures table does not name.
UNLABELLED_RGB = (200, 200, 200)
#: The one structure of a model without labels (the page's plain surface colour).
UNLABELLED = {"label": 0, "name": "surface", "color": [196, 82, 74]}
#: Structure index of a triangle or voxel whose label the table does not list.
NO_STRUCTURE = 0xFFFF


def structure_colours(model) -> np.ndarray | None:
    """(V, 3) uint8 colour of each vertex's structure, or None for a model without labels."""
    if not model.has_labels or not model.structures:
        return None
    table = {entry["label"]: entry["color"] for entry in model.structures}
    lookup = np.array([table.get(int(label), UNLABELLED_RGB) for label in np.unique(model.vertex_label)],
                      dtype=np.uint8)
    index = np.searchsorted(np.unique(model.vertex_label), model.vertex_label)
    return lookup[index]


def structure_legend(model) -> str:
    """A markdown table of the model's structures: label, name, colour, vertices."""
    counts = dict(zip(*np.unique(model.vertex_label, return_counts=True)))
    rows = [f"| {e['label']} | {e.get('name', '')} | rgb{tuple(e['color'])} | {int(counts.get(e['label'], 0))} |"
            for e in model.structures]
    return "| label | structure | colour | vertices |\n|---|---|---|---|\n" + "\n".join(rows)


def structure_table(model) -> list[dict]:
    """The model's structures, one ``{"label", "name", "color"}`` each, in the file's order
    (:data:`UNLABELLED` alone for a model without labels)."""
    if not model.has_labels or not model.structures:
        return [dict(UNLABELLED)]
    return [{"label": int(e["label"]), "name": str(e.get("name", "")), "color": [int(c) for c in e["color"]]}
            for e in model.structures]


def label_indices(model, labels: np.ndarray) -> np.ndarray:
    """Row of :func:`structure_table` of each label in ``labels`` (:data:`NO_STRUCTURE` where
    the table does not list it), uint16."""
    table = np.array([e["label"] for e in structure_table(model)], dtype=np.int64)
    labels = np.asarray(labels, dtype=np.int64)
    order = np.argsort(table, kind="stable")
    at = np.clip(np.searchsorted(table[order], labels), 0, len(table) - 1)
    found = table[order][at] == labels
    return np.where(found, order[at], NO_STRUCTURE).astype(np.uint16)


def face_structures(model) -> np.ndarray:
    """(F,) uint16: the row of :func:`structure_table` each triangle belongs to.

    A triangle takes the label most of its three vertices carry; when all three differ, its
    first vertex's.  (The surface is the boundary of all the labels together, so a structure
    is a patch of it and the patches meet along triangles whose vertices differ.)
    """
    faces = np.asarray(model.faces)
    if not model.has_labels or not model.structures:
        return np.zeros(faces.shape[0], dtype=np.uint16)
    labels = np.asarray(model.vertex_label)[faces]
    first, second, third = labels[:, 0], labels[:, 1], labels[:, 2]
    chosen = np.where((second == third) & (first != second), second, first)
    return label_indices(model, chosen)
