"""Scene loading, overrides and the registry."""

import pytest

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
