"""A look inside, the bridge's half (no browser): structures, clip-plane caps, filtered picks, views."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from browser_helpers import wait_for
from naive_bridge import first_hits
from page_models import INNER_R, OUTER_R, POOL, VESSEL, VOXEL, WALL, nested_ball
from touch_bridge import protocol
from touch_bridge.bridge_core import BridgeCore
from touch_bridge.camera import Camera
from touch_bridge.caps import Sections, cross_section
from touch_bridge.raycast import HitFilter, MeshRaycaster
from touch_bridge.structures import NO_STRUCTURE, face_structures, structure_table
from touch_bridge.synthetic import sphere_model

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def ball():
    return nested_ball()


# -- structures ------------------------------------------------------------------------------------

def test_face_structures_follow_the_majority_of_their_vertices(ball):
    rows = face_structures(ball)
    labels = np.array([s["label"] for s in structure_table(ball)])[rows]
    corner = ball.vertex_label[ball.faces]
    agree = (corner[:, 0] == corner[:, 1]) | (corner[:, 0] == corner[:, 2])
    np.testing.assert_array_equal(labels[agree], corner[agree, 0])
    two_of_three = ~agree & (corner[:, 1] == corner[:, 2])
    np.testing.assert_array_equal(labels[two_of_three], corner[two_of_three, 1])
    # the pool is inside: no surface of its own; the vessel stub has its own faces
    assert set(labels.tolist()) == {WALL, VESSEL}


def test_unlabelled_model_is_one_structure():
    model = sphere_model(n_lat=8, n_lon=10, particles=30)
    assert structure_table(model) == [{"label": 0, "name": "surface", "color": [196, 82, 74]}]
    assert not face_structures(model).any()


def test_structures_frame_round_trip(ball):
    frame = protocol.encode_structures_frame(ball)
    assert frame[:4] == protocol.STRUCTURES_MAGIC and len(frame) % 4 == 0
    decoded = protocol.decode_structures_frame(frame)
    assert decoded["version"] == ball.version
    assert [s["label"] for s in decoded["structures"]] == [WALL, POOL, VESSEL]
    np.testing.assert_array_equal(decoded["faces"], face_structures(ball))
    with pytest.raises(ValueError, match="structures frame"):
        protocol.decode_structures_frame(frame[:-4])


# -- caps ------------------------------------------------------------------------------------------

def test_cap_through_the_centre_shows_the_wall_ring_and_the_pool_disc(ball):
    cap = cross_section(ball, [[0.0, 0.0, 1.0, 0.0]], 0, step=VOXEL)  # cells of the voxels' size
    cell_area = np.linalg.norm(np.cross(cap.axis_u, cap.axis_v))
    rows = {s["label"]: i for i, s in enumerate(structure_table(ball))}
    pool = np.count_nonzero(cap.cell_structure == rows[POOL]) * cell_area
    wall = np.count_nonzero(cap.cell_structure == rows[WALL]) * cell_area
    assert pool == pytest.approx(np.pi * INNER_R ** 2, rel=0.08)
    assert wall == pytest.approx(np.pi * (OUTER_R ** 2 - INNER_R ** 2), rel=0.08)
    # every cell lies on the plane and inside the ball
    j, i = np.divmod(cap.cells.astype(np.int64), cap.cells_u)
    centres = cap.origin + (i[:, None] + 0.5) * cap.axis_u + (j[:, None] + 0.5) * cap.axis_v
    np.testing.assert_allclose(centres[:, 2], 0.0, atol=1e-12)
    assert np.linalg.norm(centres, axis=1).max() < OUTER_R + 1e-3


def test_the_default_cell_is_as_fine_as_the_surface(ball):
    sections = Sections(ball)
    corners = ball.vertices[ball.faces]
    median_edge = float(np.median(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2)))
    assert sections.cell == pytest.approx(max(VOXEL, median_edge))
    cap = sections.cross_section([[0.0, 0.0, 1.0, 0.0]], 0)
    assert np.linalg.norm(cap.axis_u) == pytest.approx(sections.cell)
    cell_area = sections.cell ** 2
    assert len(cap.cells) * cell_area == pytest.approx(np.pi * OUTER_R ** 2, rel=0.2)


def test_cap_corners_are_skinned_to_their_cells_particles(ball):
    cap = cross_section(ball, [[1.0, 0.0, 0.0, 0.0]], 0)
    np.testing.assert_allclose(cap.skin_weight.sum(axis=1), 1.0, atol=1e-6)
    assert cap.skin_index.max() < ball.n_particles
    # a corner deep inside one particle's voxels follows that particle only: rest poses give rest positions
    positions = cap.origin + cap.corners[:, :1] * cap.axis_u + cap.corners[:, 1:] * cap.axis_v
    moved = ball.particles + [0.0, 0.0, 0.003]  # everything 3 mm up: the cap rides along
    skinned = np.einsum("ck,ckx->cx", cap.skin_weight, moved[cap.skin_index] - ball.particles[cap.skin_index])
    np.testing.assert_allclose(positions + skinned, positions + [0.0, 0.0, 0.003], atol=1e-9)


def test_a_second_plane_clips_the_first_planes_cap(ball):
    sections = Sections(ball)
    alone = sections.cross_section([[0.0, 0.0, 1.0, 0.0]], 0)
    both = sections.caps([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])  # the second keeps x >= 0
    assert len(both) == 2
    j, i = np.divmod(both[0].cells.astype(np.int64), both[0].cells_u)
    x = (both[0].origin + (i[:, None] + 0.5) * both[0].axis_u + (j[:, None] + 0.5) * both[0].axis_v)[:, 0]
    assert np.all(x >= 0.0)
    assert len(both[0].cells) == pytest.approx(len(alone.cells) / 2, rel=0.1)


def test_a_plane_that_misses_the_heart_has_an_empty_cap(ball):
    cap = cross_section(ball, [[0.0, 0.0, 1.0, 0.5]], 0)  # z = -0.5 m
    assert len(cap.cells) == 0
    frame = protocol.encode_cap_frame(ball.version, [(0, cap)])
    assert protocol.decode_cap_frame(frame)["caps"][0]["cells"].shape == (0,)


def test_cap_frame_round_trip_and_truncation(ball):
    caps = Sections(ball).caps([[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.002]])
    frame = protocol.encode_cap_frame(ball.version, list(enumerate(caps)))
    assert frame[:4] == protocol.CAP_MAGIC and len(frame) % 4 == 0
    decoded = protocol.decode_cap_frame(frame)
    assert decoded["version"] == ball.version and len(decoded["caps"]) == 2
    for cap, back in zip(caps, decoded["caps"]):
        np.testing.assert_array_equal(back["cells"], cap.cells)
        np.testing.assert_array_equal(back["cell_structure"], cap.cell_structure)
        np.testing.assert_array_equal(back["skin_index"], cap.skin_index)
        assert np.all(back["skin_weight"].astype(int).sum(axis=1) == 255)
        np.testing.assert_allclose(back["skin_weight"] / 255.0, cap.skin_weight, atol=1 / 255)
        np.testing.assert_allclose(back["origin"], cap.origin, atol=1e-7)
    with pytest.raises(ValueError, match="cap frame"):
        protocol.decode_cap_frame(frame[:-8])


# -- filtered ray casts ----------------------------------------------------------------------------

def test_filtered_cast_skips_hidden_faces_and_clipped_hits(rng):
    model = sphere_model(radius=0.05, n_lat=12, n_lon=16, particles=60)
    caster = MeshRaycaster(model.vertices, model.faces, backend="numba")
    origins = np.tile([0.0, -0.3, 0.0], (20, 1)) + rng.uniform(-0.02, 0.02, (20, 3)) * [1, 0, 1]
    directions = np.tile([0.0, 1.0, 0.0], (20, 1))
    plain = caster.cast(origins, directions)
    assert plain.hit.all() and np.all(plain.points[:, 1] < 0)  # the near side (y < 0)
    # a plane keeping y >= 0 only: the near side is clipped, the rays reach the far side from inside
    clipped = caster.cast(origins, directions, skip=HitFilter(planes=np.array([[0.0, 1.0, 0.0, 0.0]])))
    assert clipped.hit.all() and np.all(clipped.points[:, 1] > 0)
    # the naive reference on the kept faces only gives the same triangles
    far = np.flatnonzero(model.vertices[model.faces].mean(axis=1)[:, 1] > 0)
    _, naive = first_hits(model.vertices, model.faces[far], origins, directions)
    np.testing.assert_array_equal(far[naive], clipped.triangles)
    # hiding the far faces as well leaves nothing to hit
    keep = np.zeros(model.faces.shape[0], bool)
    hidden = caster.cast(origins, directions, skip=HitFilter(keep_faces=keep))
    assert not hidden.hit.any()


def test_filter_refuses_bad_planes_and_masks():
    model = sphere_model(n_lat=6, n_lon=8, particles=20)
    caster = MeshRaycaster(model.vertices, model.faces, backend="numba")
    ray = (np.zeros((1, 3)), np.array([[0.0, 1.0, 0.0]]))
    with pytest.raises(ValueError, match="finite"):
        caster.cast(*ray, skip=HitFilter(planes=np.array([[0.0, np.nan, 1.0, 0.0]])))
    with pytest.raises(ValueError, match="keep_faces"):
        caster.cast(*ray, skip=HitFilter(keep_faces=np.ones(3, bool)))


# -- the view message ------------------------------------------------------------------------------

def _view(**fields) -> str:
    return json.dumps({"type": "view", **fields})


def test_view_message_is_normalised():
    parsed = protocol.parse_client_message(_view(clip=[[0, 0, 2, -0.02]], hidden=[3, 1, 3]))
    assert parsed == {"type": "view", "clip": [[0.0, 0.0, 1.0, -0.01]], "hidden": [1, 3]}
    assert protocol.parse_client_message(_view()) == {"type": "view", "clip": [], "hidden": []}


@pytest.mark.parametrize("fields, reason", [
    ({"clip": [[0, 0, 1, float("nan")]]}, "not allowed"),
    ({"clip": [[0, 0, 1, 1e400]]}, "not allowed"),
    ({"clip": [[0, 0, 0, 1]]}, "zero normal"),
    ({"clip": [[0, 0, 1]]}, "list of 4"),
    ({"clip": [[0, 0, 1, 0]] * 4}, "at most 3"),
    ({"clip": [[0, 0, 1, 5000]]}, "from the origin"),
    ({"clip": [[0, True, 1, 0]]}, "must be a number"),
    ({"hidden": ["205"]}, "integer label"),
    ({"hidden": [1.5]}, "integer label"),
    ({"hidden": [2 ** 40]}, "integer label"),
    ({"hidden": 7}, "at most"),
])
def test_bad_view_messages_are_refused(fields, reason):
    raw = json.dumps({"type": "view", **fields})
    with pytest.raises(ValueError, match=reason):
        protocol.parse_client_message(raw)


class _Page:
    def __init__(self) -> None:
        self.models, self.frames = [], []

    def send_model(self, model) -> None:
        self.models.append(model)

    def send_poses(self, version, positions, orientations) -> None:
        pass

    def send_status(self, status) -> None:
        pass

    def send_to(self, client_id, frame) -> None:
        self.frames.append((client_id, frame))


@pytest.fixture
def core(ball):
    events, page = [], _Page()
    bridge = BridgeCore(emit_touch=events.append, emit_cut=lambda stroke: None, page=page, backend="numba")
    bridge.set_model(ball)
    bridge.on_poses(ball.version, ball.particles, np.tile(IDENTITY, (ball.n_particles, 1)))
    bridge.events, bridge.sent = events, page
    yield bridge
    bridge.close()


def _down(camera: Camera, pixel, touch_id="1") -> dict:
    return {"type": "touch", "phase": "down", "id": touch_id, "x": float(pixel[0]), "y": float(pixel[1]),
            "camera": camera.to_dict()}


def _camera() -> Camera:
    return Camera.look_at([0.0, -0.15, 0.0], [0.0, 0.0, 0.0], width=400, height=400)


def test_a_clipped_part_cannot_be_grabbed_through_the_plane(core, ball):
    camera = _camera()
    core.on_page_message("c1", _down(camera, (200, 200), "open"))
    near = core.events[-1].point
    assert near[1] == pytest.approx(-OUTER_R, abs=1.5e-3)  # the wall facing the camera
    core.on_page_message("c1", protocol.parse_client_message(_view(clip=[[0, 1, 0, 0]])))  # keeps y >= 0
    core.on_page_message("c1", _down(camera, (200, 200), "through"))
    far = core.events[-1].point
    assert far[1] == pytest.approx(OUTER_R, abs=1.5e-3)  # the far wall, reached through the opening
    # another page without the plane still grabs the near wall
    core.on_page_message("c2", _down(camera, (200, 200), "other"))
    assert core.events[-1].point[1] < 0


def test_a_hidden_structure_cannot_be_touched(core, ball):
    top = Camera.look_at([0.0, 0.0, 0.15], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0], width=400, height=400)
    core.on_page_message("c1", _down(top, (200, 200), "stub"))
    assert core.events[-1].point[2] > OUTER_R  # the vessel stub on top
    core.on_page_message("c1", protocol.parse_client_message(_view(hidden=[VESSEL])))
    core.on_page_message("c1", _down(top, (200, 200), "under"))
    # the surface is the outside of all labels together: where the stub stood there is a hole,
    # and the ray reaches the wall's far side through it
    assert core.events[-1].point[2] == pytest.approx(-OUTER_R, abs=1.5e-3)
    core.on_page_message("c1", protocol.parse_client_message(_view(hidden=[WALL, VESSEL])))
    before = len(core.events)
    core.on_page_message("c1", _down(top, (200, 200), "nothing"))
    assert len(core.events) == before and core.stats.page_misses == 1


def test_an_unknown_structure_is_refused_and_the_view_kept(core):
    core.on_page_message("c1", protocol.parse_client_message(_view(hidden=[VESSEL])))
    with pytest.raises(protocol.MessageRefused, match="unknown structure 999"):
        core.on_page_message("c1", protocol.parse_client_message(_view(hidden=[999])))
    assert core.views.view("c1").hidden == {VESSEL}
    assert core.stats.page_errors == 1


def test_a_view_gets_its_caps_and_a_gone_page_is_forgotten(core, ball):
    core.on_page_message("c1", protocol.parse_client_message(_view(clip=[[0, 0, 1, 0]])))
    wait_for(lambda: core.sent.frames, timeout=10, what="the cap frame")
    client, frame = core.sent.frames[-1]
    assert client == "c1"
    decoded = protocol.decode_cap_frame(frame)
    assert decoded["version"] == ball.version and len(decoded["caps"][0]["cells"]) > 50
    core.on_page_disconnect("c1")
    assert core.views.view("c1") is None


def test_a_new_model_sends_its_caps_to_the_pages_with_planes(core, ball):
    # the bridge hands the page the model before its own parts have it, so a page's view can
    # come in while the bridge still holds the old model: the new model's caps must follow anyway
    core.on_page_message("c1", protocol.parse_client_message(_view(clip=[[0, 0, 1, 0]])))
    core.on_page_message("c2", protocol.parse_client_message(_view(hidden=[VESSEL])))
    wait_for(lambda: core.sent.frames, timeout=10, what="the first cap frame")
    newer = dataclasses.replace(ball, cut_history=[{"note": "another version"}])
    assert newer.version != ball.version
    core.set_model(newer)
    wait_for(lambda: any(protocol.decode_cap_frame(frame)["version"] == newer.version
                         for _, frame in core.sent.frames), timeout=10, what="the new model's caps")
    assert {client for client, frame in core.sent.frames
            if protocol.decode_cap_frame(frame)["version"] == newer.version} == {"c1"}


def test_no_structure_sentinel_for_unlisted_labels(ball):
    from touch_bridge.structures import label_indices
    np.testing.assert_array_equal(label_indices(ball, np.array([WALL, 77, VESSEL])), [0, NO_STRUCTURE, 2])
