"""The touch page's wire format: parsing of page messages, binary frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from touch_bridge import protocol
from touch_bridge.camera import Camera
from touch_bridge.skin import top_k_weights
from touch_bridge.synthetic import sphere_model

CAMERA = {"p": [0.0, -0.3, 0.0], "q": [0.7071067811865476, 0.0, 0.0, 0.7071067811865476], "fov": 45.0,
          "w": 800, "h": 600}


def _dump(message) -> str:
    return json.dumps(message)


@pytest.fixture(scope="module")
def model():
    return sphere_model(n_lat=8, n_lon=12, particles=40)


@pytest.mark.parametrize("message", [
    {"type": "hello", "viewport": [800, 600]},
    {"type": "hello", "viewport": [800, 600], "acks": True},
    {"type": "ack", "serial": 4294967295},
    {"type": "touch", "phase": "down", "id": "s1-1-0", "x": 10, "y": 20.5, "camera": CAMERA},
    {"type": "touch", "phase": "move", "id": "s1-1-0", "x": -3.0, "y": 620.0, "camera": CAMERA},
    {"type": "touch", "phase": "up", "id": "s1-1-0"},
    {"type": "touch", "phase": "cancel", "id": "s1-1-0", "x": 1, "y": 2, "camera": CAMERA},
    {"type": "pin", "id": "a"},
    {"type": "unpin", "id": "a.b:c_d-e"},
    {"type": "clear_pins"},
    {"type": "cut", "points": [[1, 2], [3, 4], [5.5, 6]], "camera": CAMERA},
])
def test_valid_messages_round_trip(message):
    for raw in (_dump(message), _dump(message).encode()):
        parsed = protocol.parse_client_message(raw)
        assert parsed == json.loads(_dump(message)) | parsed  # nothing lost
        assert json.loads(json.dumps(parsed)) == parsed       # plain JSON types
        if "camera" in parsed:
            Camera.from_dict(parsed["camera"])                 # the mapper accepts it
            assert all(isinstance(c, float) for c in parsed["camera"]["p"])


def test_unknown_keys_are_dropped():
    parsed = protocol.parse_client_message(_dump({"type": "pin", "id": "a", "extra": [1, 2]}))
    assert parsed == {"type": "pin", "id": "a"}


def _touch(**changes):
    message = {"type": "touch", "phase": "down", "id": "t1", "x": 1.0, "y": 2.0, "camera": dict(CAMERA)}
    message.update(changes)
    return message


def _without(message, key):
    return {k: v for k, v in message.items() if k != key}


def _camera(**changes):
    return _touch(camera={**CAMERA, **changes})


MALFORMED = {
    "not json": ("{type: touch}", "not JSON"),
    "truncated": ('{"type": "pin", "id": "a"', "not JSON"),
    "not an object": ("[1, 2, 3]", "JSON object"),
    "a string": ('"pin"', "JSON object"),
    "not utf-8": (b'{"type": "pin", "id": "\xff"}', "UTF-8"),
    "no type": (_dump({"id": "a"}), "unknown type"),
    "unknown type": (_dump({"type": "explode"}), "unknown type"),
    "type not a string": (_dump({"type": 3}), "unknown type"),
    "bad phase": (_dump(_touch(phase="hover")), "phase"),
    "missing id": (_dump(_without(_touch(), "id")), "missing field 'id'"),
    "empty id": (_dump(_touch(id="")), "'id'"),
    "long id": (_dump(_touch(id="a" * 65)), "'id'"),
    "id with space": (_dump(_touch(id="a b")), "'id' may hold"),
    "id not a string": (_dump(_touch(id=7)), "'id'"),
    "missing x": (_dump(_without(_touch(), "x")), "missing field 'x'"),
    "missing camera": (_dump(_without(_touch(), "camera")), "missing field 'camera'"),
    "x is a string": (_dump(_touch(x="1")), "x must be a number"),
    "x is bool": (_dump(_touch(x=True)), "x must be a number"),
    "x NaN": ('{"type":"touch","phase":"down","id":"a","x":NaN,"y":1,"camera":' + _dump(CAMERA) + "}", "finite"),
    "y Infinity": ('{"type":"touch","phase":"down","id":"a","x":1,"y":Infinity,"camera":' + _dump(CAMERA) + "}",
                   "finite"),
    "x huge": (_dump(_touch(x=1e300)), "out of range"),
    "x overflow": ('{"type":"touch","phase":"down","id":"a","x":1e999,"y":1,"camera":' + _dump(CAMERA) + "}",
                   "finite"),
    "camera not object": (_dump(_touch(camera=[1, 2])), "'camera' must be an object"),
    "camera missing fov": (_dump(_touch(camera=_without(CAMERA, "fov"))), "missing 'fov'"),
    "camera p short": (_dump(_camera(p=[0, 0])), "camera.p"),
    "camera q NaN": ('{"type":"touch","phase":"down","id":"a","x":1,"y":1,"camera":'
                     '{"p":[0,0,0],"q":[0,0,0,NaN],"fov":45,"w":8,"h":6}}', "finite"),
    "camera q zero": (_dump(_camera(q=[0, 0, 0, 0])), "zero length"),
    "camera fov 0": (_dump(_camera(fov=0)), "camera.fov"),
    "camera fov 180": (_dump(_camera(fov=180)), "camera.fov"),
    "camera w 0": (_dump(_camera(w=0)), "viewport"),
    "camera h huge": (_dump(_camera(h=1e6)), "viewport"),
    "pin without id": (_dump({"type": "pin"}), "missing field 'id'"),
    "hello without viewport": (_dump({"type": "hello"}), "missing field 'viewport'"),
    "hello negative viewport": (_dump({"type": "hello", "viewport": [-1, 5]}), "viewport"),
    "hello acks not bool": (_dump({"type": "hello", "viewport": [8, 6], "acks": 1}), "acks"),
    "ack without serial": (_dump({"type": "ack"}), "serial"),
    "ack serial float": (_dump({"type": "ack", "serial": 1.5}), "serial"),
    "ack serial negative": (_dump({"type": "ack", "serial": -1}), "serial"),
    "ack serial bool": (_dump({"type": "ack", "serial": True}), "serial"),
    "cut one point": (_dump({"type": "cut", "points": [[1, 2]], "camera": CAMERA}), "at least 2"),
    "cut no points": (_dump({"type": "cut", "camera": CAMERA}), "missing field 'points'"),
    "cut points not list": (_dump({"type": "cut", "points": "12", "camera": CAMERA}), "at least 2"),
    "cut bad point": (_dump({"type": "cut", "points": [[1, 2], [3]], "camera": CAMERA}), r"points\[1\]"),
    "cut too many points": (_dump({"type": "cut", "points": [[1, 2]] * (protocol.MAX_CUT_POINTS + 1),
                                   "camera": CAMERA}), "too many cut points"),
    "cut without camera": (_dump({"type": "cut", "points": [[1, 2], [3, 4]]}), "missing field 'camera'"),
    "oversized": (_dump({"type": "pin", "id": "a", "pad": "x" * protocol.MAX_MESSAGE_BYTES}), "oversized"),
    "oversized bytes": (b" " * (protocol.MAX_MESSAGE_BYTES + 1), "oversized"),
    "deep nesting": ("[" * 30000 + "]" * 30000, "nested too deeply|JSON object"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_messages_are_refused_with_a_reason(name):
    raw, reason = MALFORMED[name]
    with pytest.raises(ValueError, match=reason):
        protocol.parse_client_message(raw)


def test_non_text_input_is_refused():
    with pytest.raises(ValueError, match="expected str or bytes"):
        protocol.parse_client_message(12)  # type: ignore[arg-type]


def test_model_frame_round_trip(model):
    frame = protocol.encode_model_frame(model)
    assert frame[:4] == protocol.MODEL_MAGIC
    decoded = protocol.decode_model_frame(frame)
    assert decoded["version"] == model.version
    np.testing.assert_array_equal(decoded["vertices"], model.vertices.astype(np.float32))
    np.testing.assert_array_equal(decoded["faces"], model.faces)
    np.testing.assert_array_equal(decoded["particles"], model.particles.astype(np.float32))
    np.testing.assert_array_equal(decoded["edges"], model.edges)
    indices, weights = top_k_weights(model, 4)
    np.testing.assert_array_equal(decoded["skin_index"], indices)
    np.testing.assert_array_equal(decoded["skin_weight"], weights)
    np.testing.assert_allclose(decoded["skin_weight"].sum(axis=1), 1.0, atol=1e-6)
    # every section is 4-byte aligned, so the page can view it without copying
    assert len(frame) % 4 == 0


def test_model_frame_with_odd_index_section_is_padded():
    model = sphere_model(n_lat=3, n_lon=3, particles=8, k=1)  # V = 2*3 + 2 = 8 vertices
    frame = protocol.encode_model_frame(model, k=1)
    decoded = protocol.decode_model_frame(frame)
    assert decoded["skin_index"].shape == (model.n_vertices, 1)
    assert len(frame) % 4 == 0


@pytest.mark.parametrize("cut", [8, 40, -4])
def test_truncated_model_frame_is_refused(model, cut):
    frame = protocol.encode_model_frame(model)
    with pytest.raises(ValueError, match="model frame"):
        protocol.decode_model_frame(frame[:cut] if cut > 0 else frame[:cut])


def test_pose_frame_round_trip(rng):
    positions = rng.normal(size=(17, 3))
    orientations = rng.normal(size=(17, 4))
    orientations /= np.linalg.norm(orientations, axis=1, keepdims=True)
    frame = protocol.encode_pose_frame(123456789, positions, orientations, serial=2 ** 32 + 5, stamp=12.5)
    assert len(frame) == 24 + 17 * 28
    version, serial, stamp, p, q = protocol.decode_pose_frame(frame)
    assert (version, serial, stamp) == (123456789, 5, 12.5)
    np.testing.assert_array_equal(p, positions.astype(np.float32))
    np.testing.assert_array_equal(q, orientations.astype(np.float32))


def test_pose_frame_bad_input(rng):
    with pytest.raises(ValueError, match="positions"):
        protocol.encode_pose_frame(1, np.zeros((3, 2)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="orientations"):
        protocol.encode_pose_frame(1, np.zeros((3, 3)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="uint32"):
        protocol.encode_pose_frame(-1, np.zeros((3, 3)), np.zeros((3, 4)))
    frame = protocol.encode_pose_frame(1, np.zeros((3, 3)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="do not hold"):
        protocol.decode_pose_frame(frame[:-4])
    with pytest.raises(ValueError, match="magic"):
        protocol.decode_pose_frame(b"XXXX" + frame[4:])


def test_text_frames_are_strict_json():
    assert json.loads(protocol.encode_text("status", rate=np.float32(60.0), n=np.int64(3),
                                           xs=np.arange(2))) == {"type": "status", "rate": 60.0, "n": 3,
                                                                 "xs": [0, 1]}
    with pytest.raises(ValueError):
        protocol.encode_text("status", rate=float("nan"))


# -- fuzzing: only the documented ValueError ever comes out --------------------------------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=30)


def _near_valid():
    """Messages with the right shape and random field values (reaches the deep checks)."""
    number = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(), st.text(max_size=3),
                       st.booleans(), st.none())
    camera = st.fixed_dictionaries({"p": st.lists(number, max_size=4), "q": st.lists(number, max_size=5),
                                    "fov": number, "w": number, "h": number})
    return st.one_of(
        st.fixed_dictionaries({"type": st.just("touch"), "phase": st.sampled_from(protocol.TOUCH_PHASES + ("x",)),
                               "id": st.text(max_size=70), "x": number, "y": number, "camera": camera}),
        st.fixed_dictionaries({"type": st.just("cut"), "points": st.lists(st.lists(number, max_size=3), max_size=6),
                               "camera": camera}),
        st.fixed_dictionaries({"type": st.sampled_from(["pin", "unpin"]), "id": _json_values}),
        st.fixed_dictionaries({"type": st.just("hello"), "viewport": st.lists(number, max_size=3)}))


def _check(raw) -> None:
    try:
        parsed = protocol.parse_client_message(raw)
    except ValueError as error:
        assert str(error).startswith("message:")
        return
    assert parsed["type"] in protocol.MESSAGE_TYPES
    json.dumps(parsed, allow_nan=False)  # whatever passes is finite, plain JSON
    if "camera" in parsed:
        Camera.from_dict(parsed["camera"])


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200)))
def test_fuzz_raw_frames(raw):
    _check(raw)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(_json_values, _near_valid()))
def test_fuzz_json_messages(message):
    _check(json.dumps(message))


def test_model_frame_carries_structure_colours_or_none():
    from touch_bridge.synthetic import sphere_model

    plain = sphere_model(radius=0.05, n_lat=8, n_lon=10, particles=30, seed=1)
    colours = protocol.decode_model_frame(protocol.encode_model_frame(plain))["colours"]
    assert colours.shape == (plain.n_vertices, 4) and not colours[:, 3].any()  # no labels: alpha 0
    upper = plain.particles[:, 2] > 0
    labelled = plain.replace(
        voxel_label=np.where(upper, 2, 1)[plain.voxel_particle], particle_label=np.where(upper, 2, 1),
        vertex_label=np.where(plain.vertices[:, 2] > 0, 2, 1),
        structures=[{"label": 1, "name": "a", "color": [1, 2, 3]}, {"label": 2, "name": "b", "color": [4, 5, 6]}])
    colours = protocol.decode_model_frame(protocol.encode_model_frame(labelled))["colours"]
    top = labelled.vertices[:, 2] > 0
    assert np.all(colours[top] == [4, 5, 6, 255]) and np.all(colours[~top] == [1, 2, 3, 255])
