"""Scene loading, overrides, typed changes (Scene.with_values) and the registry."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbfcli.errors import InputError, SceneError
from pbfcli.scene import PARAMETERS, apply_overrides, loads_scene, parameter_table, parse_value
from tests.conftest import REPO, small_scene_text


def test_readme_parameter_table_is_generated_from_the_registry():
    readme = (REPO / "README.md").read_text()
    start = readme.index("<!-- parameter-table:start -->") + len("<!-- parameter-table:start -->")
    end = readme.index("<!-- parameter-table:end -->")
    assert readme[start:end].strip() == parameter_table().strip()


def test_defaults_are_filled_and_sections_stay_off():
    scene = loads_scene(small_scene_text())
    assert scene.get("fluid.rest_density") == 1000.0
    assert scene.get("physics.relaxation") == PARAMETERS["physics.relaxation"].default
    assert not scene.enabled("physics.vorticity") and not scene.enabled("obstacle")


def test_overrides_are_typed():
    assert parse_value("0.05") == 0.05 and parse_value("4") == 4
    assert parse_value("[1, 2, 3]") == [1, 2, 3] and parse_value("float64") == "float64"
    assert parse_value('"quoted"') == "quoted" and parse_value("true") is True
    doc = apply_overrides({"fluid": {"block": [{"min": [0, 0, 0]}]}},
                          ["fluid.block.0.max=[1,1,1]", "fluid.block[1].min=[0,0,0]",
                           "physics.vorticity.epsilon=0.001"])
    assert doc["fluid"]["block"][0]["max"] == [1, 1, 1]
    assert doc["fluid"]["block"][1] == {"min": [0, 0, 0]}
    assert doc["physics"]["vorticity"]["epsilon"] == 0.001


def test_set_enables_a_section():
    scene = loads_scene(small_scene_text(), overrides=["physics.vorticity.epsilon=0.001"])
    assert scene.enabled("physics.vorticity")
    assert scene.get("physics.vorticity.epsilon") == 0.001


def test_errors_name_key_value_and_allowed():
    with pytest.raises(SceneError) as err:
        loads_scene(small_scene_text(), overrides=["output.fps=-3"])
    assert err.value.key == "output.fps" and err.value.value == -3
    assert ">= 1e-06" in str(err.value)
    with pytest.raises(InputError):
        apply_overrides({}, ["novalue"])


def test_obstacle_keys_checked_per_type():
    with pytest.raises(SceneError, match="obstacle\\[0\\].radius"):
        loads_scene(small_scene_text(), overrides=["obstacle.0.type=sphere",
                                                   "obstacle.0.center=[0.1,0.1,0.1]"])
    with pytest.raises(SceneError, match="not a key of a box"):
        loads_scene(small_scene_text(), overrides=[
            "obstacle.0.type=box", "obstacle.0.min=[0,0,0]", "obstacle.0.max=[0.1,0.1,0.1]",
            "obstacle.0.radius=1"])


def test_yaml_single_table_for_a_list_is_accepted():
    text = """
simulation: {steps: 2, backend: cpu}
fluid:
  spacing: 0.05
  block: {min: [0, 0, 0], max: [0.2, 0.2, 0.2]}
domain: {max: [0.4, 0.4, 0.4]}
"""
    scene = loads_scene(text, fmt="yaml")
    assert len(scene.get("fluid.block")) == 1


def test_render_size_allows_what_the_renderer_draws():
    from pbfcli.render import MAX_IMAGE_SIDE

    ok = loads_scene(small_scene_text(), overrides=[f"render.size=[{MAX_IMAGE_SIDE}, 16]"])
    assert ok.get("render.size") == [MAX_IMAGE_SIDE, 16]
    with pytest.raises(SceneError) as err:
        loads_scene(small_scene_text(), overrides=[f"render.size=[{MAX_IMAGE_SIDE + 1}, 720]"])
    assert f"16 to {MAX_IMAGE_SIDE}" in str(err.value)


# --------------------------------------------------------------------------- typed changes

@pytest.mark.parametrize("sets, changes", [
    (["fluid.spacing=0.04"], {"fluid": {"spacing": 0.04}}),
    (["simulation.iterations=7", "simulation.precision=float32"],
     {"simulation": {"iterations": 7, "precision": "float32"}}),
    (["physics.gravity=[0, -1.5, 0]"], {"physics": {"gravity": [0, -1.5, 0]}}),
    (["physics.vorticity.epsilon=0.001"], {"physics": {"vorticity": {"epsilon": 0.001}}}),
    (["physics.viscosity={}"], {"physics": {"viscosity": {}}}),
    (["fluid.block[0].velocity=[1, 0, 0]", "fluid.block.1.min=[0.4, 0, 0]",
      "fluid.block.1.max=[0.5, 0.1, 0.1]"],
     {"fluid": {"block": {0: {"velocity": [1, 0, 0]},
                          1: {"min": [0.4, 0, 0], "max": [0.5, 0.1, 0.1]}}}}),
    (['obstacle=[{type = "sphere", center = [0.4, 0.1, 0.15], radius = 0.05}]'],
     {"obstacle": [{"type": "sphere", "center": [0.4, 0.1, 0.15], "radius": 0.05}]}),
    (["domain.piston.face=-x", "domain.piston.motion.type=oscillate",
      "domain.piston.motion.axis=[1, 0, 0]", "domain.piston.motion.amplitude=0.01",
      "domain.piston.motion.period=1.0"],
     {"domain": {"piston": {"face": "-x", "motion": {"type": "oscillate", "axis": (1, 0, 0),
                                                     "amplitude": 0.01, "period": 1.0}}}}),
])
def test_with_values_is_the_set_route_with_typed_values(sets, changes):
    base = loads_scene(small_scene_text())
    typed = base.with_values(changes)
    by_set = loads_scene(small_scene_text(), overrides=sets)
    assert typed.resolved == by_set.resolved and typed.document == by_set.document
    assert json.dumps(typed.resolved) == json.dumps(by_set.resolved)  # the keys' order too
    # the recorded overrides are --set strings that rebuild the scene from the text as given
    assert typed.given_text == base.given_text and typed.source == base.source
    assert loads_scene(typed.given_text, overrides=typed.overrides).resolved == typed.resolved
    assert base.overrides == () and base.resolved == loads_scene(small_scene_text()).resolved


def test_with_values_records_its_changes_after_the_earlier_overrides():
    base = loads_scene(small_scene_text(), overrides=["simulation.iterations=3"])
    scene = base.with_values({"fluid": {"spacing": 0.04}}).with_values(
        {"simulation": {"precision": "float32"}, "physics": {"vorticity": {}}})
    assert scene.overrides == ("simulation.iterations=3", "fluid.spacing=0.04",
                               'simulation.precision="float32"', "physics.vorticity={}")
    assert scene.get("simulation.iterations") == 3 and scene.get("fluid.spacing") == 0.04
    assert scene.get("physics.vorticity.epsilon") == PARAMETERS["physics.vorticity.epsilon"].default
    # a table the scene has already is left as it is by {}, and nothing is recorded for it
    assert scene.with_values({"physics": {"vorticity": {}}}).overrides == scene.overrides


@pytest.mark.parametrize("key, value, named", [
    ("simulation.iterations", -1, None), ("simulation.iterations", "4", None),
    ("fluid.spacing", "0.02", None), ("fluid.spacing", 0.0, None),
    ("simulation.precision", "float16", None), ("output.fps", -3, None),
    ("simulation.iteratons", 4, None), ("physics.gravity", [0, 1], None),
    ("fluid.block[0].max", [9, 9, 9], None), ("physics.tensile.n", 2.5, None),
    ("domain.piston", {"face": "-x"}, "domain.piston.motion"),
])
def test_with_values_refuses_what_set_refuses_with_the_same_line(key, value, named):
    """Typed values are checked, never parsed: the string "0.02" is no spacing."""
    from pbfcli.scene import format_value, nested_values

    base = loads_scene(small_scene_text())
    with pytest.raises(SceneError) as typed:
        base.with_values(nested_values({key: value}))
    with pytest.raises(SceneError) as by_set:
        loads_scene(small_scene_text(), overrides=[f"{key}={format_value(value)}"])
    assert str(typed.value) == str(by_set.value) and "\n" not in str(typed.value)
    error = typed.value
    assert error.key == (named or key) and error.allowed and error.allowed in str(error)
    assert named or error.value == value


def test_with_values_refuses_a_shape_that_is_no_scene_change():
    base = loads_scene(small_scene_text())
    with pytest.raises(InputError, match="a table of keys and values"):
        base.with_values(4)
    with pytest.raises(InputError, match=r"fluid\[0\]: a key is a string"):
        base.with_values({"fluid": {0: {"spacing": 0.1}}})
    with pytest.raises(InputError, match=r"fluid.block\[5\].min: index 5 is out of range"):
        base.with_values({"fluid": {"block": {5: {"min": [0, 0, 0]}}}})
    with pytest.raises(SceneError, match="a list of 3 finite numbers") as err:  # no array
        base.with_values({"domain": {"max": np.array([1.0, 1.0, 1.0])}})
    assert err.value.key == "domain.max"


_VALUES = st.one_of(
    st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
    st.text(max_size=8), st.lists(st.floats(-1e3, 1e3) | st.integers(-9, 9), max_size=4),
    st.lists(st.text(max_size=3), max_size=2), st.lists(st.booleans(), max_size=2))


@settings(max_examples=150, deadline=None)
@given(key=st.sampled_from(sorted(k.replace("[]", "[0]") for k in PARAMETERS
                                  if not k.startswith(("obstacle", "emitter", "sink",
                                                       "domain.piston")))),
       value=_VALUES)
def test_any_typed_value_gives_what_its_set_string_gives(key, value):
    """The promise: for any key and value, with_values and --set of the recorded string agree,
    both on the scene and on the error line."""
    from pbfcli.scene import format_value, nested_values

    base = loads_scene(small_scene_text())
    try:
        typed = base.with_values(nested_values({key: value}))
    except InputError as exc:
        with pytest.raises(InputError) as by_set:
            loads_scene(small_scene_text(), overrides=[f"{key}={format_value(value)}"])
        assert str(by_set.value) == str(exc)
        return
    (recorded,) = typed.overrides
    by_set = loads_scene(small_scene_text(), overrides=[recorded])
    assert by_set.resolved == typed.resolved and by_set.document == typed.document
