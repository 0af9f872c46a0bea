"""Scenario files: bundled ones load, bad ones are refused naming the key."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agents.control.params import ControllerParams
from sim.world.scenario import (
    ScenarioError,
    bundled_scenarios,
    load_scenario,
    random_positions,
    scenario_from_table,
)

BUNDLED = [name for name, _ in bundled_scenarios()]
REQUIRED_BUNDLED = {
    "paper-uniform-20",
    "paper-gaussian-20",
    "paper-line-20",
    "paper-disk-20",
    "paper-lqr-3-near",
    "paper-lqr-3-far",
    "paper-lqr-20",
    "hexagon-mixture-12",
    "triangle-uniform-10",
}

SECTIONS = {
    "region": "box = [0, 0, 1, 1]",
    "density": 'kind = "uniform"',
    "robots": "count = 5\nseed = 1",
    "controller": 'kind = "drhcc"\neta = 0.02',
    "timing": "dt = 0.01\nhorizon = 10\nupdate_every = 1\nduration = 1.0",
    "stop": "residual_tol = 1e-3",
}


def scenario_text(top: str = "", **sections: str | None) -> str:
    """A valid scenario file; a section given replaces the default body, None drops it."""
    body = {**SECTIONS, **sections}
    parts = [top] + [f"[{k}]\n{v}" for k, v in body.items() if v is not None]
    return "\n".join(parts) + "\n"


def write(tmp_path: Path, text: str, name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def load_error(tmp_path: Path, text: str, **kwargs: object) -> str:
    """The ScenarioError message for ``text``; it must be one line."""
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path), **kwargs)  # type: ignore[arg-type]
    message = str(info.value)
    assert "\n" not in message
    return message


# --- bundled ------------------------------------------------------------------------


def test_bundled_list_is_sorted_and_complete() -> None:
    """bundled_scenarios() is sorted by name and holds every scenario of the paper."""
    assert BUNDLED == sorted(BUNDLED)
    assert REQUIRED_BUNDLED <= set(BUNDLED)
    for _, description in bundled_scenarios():
        assert description and "\n" not in description


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_scenario_loads(name: str) -> None:
    """Each bundled scenario loads with distinct, read-only starts inside its region."""
    s = load_scenario(name)
    assert s.name == name and s.source == name
    n = len(s.ids)
    assert s.positions.shape == (n, 2) and n >= 1
    assert len(set(s.ids)) == n
    assert np.all(s.region.contains(s.positions))
    d = np.linalg.norm(s.positions[:, None] - s.positions[None], axis=-1)
    assert np.min(d[~np.eye(n, dtype=bool)], initial=np.inf) > 1e-9 * s.region.diameter
    assert not s.positions.flags.writeable
    assert s.duration > 0 and s.residual_tol > 0
    assert s.table["density"] is s.density_table


def test_bundled_square_scenarios_share_parameters() -> None:
    """The unit-square scenarios use one parameter set and one duration."""
    loaded = [
        load_scenario(n)
        for n in ("paper-uniform-20", "paper-gaussian-20", "paper-line-20", "paper-disk-20")
    ]
    assert len({s.params for s in loaded}) == 1
    assert len({(s.duration, s.residual_tol) for s in loaded}) == 1


@pytest.mark.parametrize("name", ["paper-lqr-3-near", "paper-lqr-3-far", "paper-lqr-20"])
def test_lqr_scenarios_are_in_the_ten_metre_box(name: str) -> None:
    """The LQR comparison scenarios live in [0, 10]^2 with explicit starts."""
    s = load_scenario(name)
    assert np.allclose(s.region.vertices.min(axis=0), 0.0)
    assert np.allclose(s.region.vertices.max(axis=0), 10.0)
    assert "positions" in s.table["robots"]
    assert np.all(s.region.contains(s.positions, tol=-1e-6))  # strictly inside


# --- loading ------------------------------------------------------------------------


def test_good_file_loads_with_its_values(tmp_path: Path) -> None:
    """A valid file gives its values, the file stem as name and the path as source."""
    path = write(tmp_path, scenario_text(), "my-case.toml")
    s = load_scenario(str(path))
    assert s.name == "my-case" and s.source == str(path)
    assert s.params.eta == 0.02 and s.params.horizon == 10 and s.ids == (0, 1, 2, 3, 4)
    assert s.density_table == {"kind": "uniform"}


def test_unknown_name_lists_bundled() -> None:
    """An unknown scenario name is refused with the list of bundled names."""
    with pytest.raises(ScenarioError, match="paper-uniform-20"):
        load_scenario("no-such-scenario")


def test_unreadable_file_is_refused(tmp_path: Path) -> None:
    """A missing .toml file is refused naming the file."""
    with pytest.raises(ScenarioError, match="missing.toml"):
        load_scenario(str(tmp_path / "missing.toml"))


def test_toml_syntax_error_is_refused(tmp_path: Path) -> None:
    """A TOML syntax error is refused as a one-line ScenarioError."""
    assert "TOML syntax error" in load_error(tmp_path, "[region\nbox = [0, 0, 1, 1]\n")


def test_missing_optional_tables_use_defaults(tmp_path: Path) -> None:
    """Without [controller], [timing], [stop] the defaults hold (duration 1 s, tol 1e-3)."""
    path = write(tmp_path, scenario_text(controller=None, timing=None, stop=None))
    s = load_scenario(str(path))
    assert s.params == ControllerParams()
    assert s.duration == 1.0 and s.residual_tol == 1e-3


@pytest.mark.parametrize("table", ["region", "density", "robots"])
def test_missing_required_table_is_refused(tmp_path: Path, table: str) -> None:
    """A missing [region], [density] or [robots] table is refused naming it."""
    assert load_error(tmp_path, scenario_text(**{table: None})).startswith(f"{table}:")


def test_table_that_is_not_a_table_is_refused(tmp_path: Path) -> None:
    """region = 3 instead of a [region] table is refused naming region."""
    text = "region = 3\n" + scenario_text(region=None)
    assert load_error(tmp_path, text).startswith("region:")


def test_unknown_top_level_key_is_refused(tmp_path: Path) -> None:
    """An unknown top-level table is refused naming it and the known ones."""
    message = load_error(tmp_path, scenario_text() + "[solver]\ntol = 1\n")
    assert message.startswith("solver:") and "controller" in message


@pytest.mark.parametrize("table", ["region", "robots", "controller", "timing", "stop"])
def test_unknown_key_in_table_is_refused(tmp_path: Path, table: str) -> None:
    """An unknown key in any table is refused naming table.key and the known keys."""
    text = scenario_text(**{table: SECTIONS[table] + "\nbogus = 1"})
    message = load_error(tmp_path, text)
    assert message.startswith(f"{table}.bogus:") and "known:" in message


def test_unknown_density_key_is_refused(tmp_path: Path) -> None:
    """An unknown key in [density] is refused naming density.key."""
    text = scenario_text(density='kind = "uniform"\nbogus = 1')
    assert "density.bogus" in load_error(tmp_path, text)


def test_name_must_be_a_string(tmp_path: Path) -> None:
    """name = 3 is refused naming name."""
    assert load_error(tmp_path, scenario_text("name = 3")).startswith("name:")


def test_description_must_be_one_line(tmp_path: Path) -> None:
    """A multi-line description is refused naming description."""
    text = scenario_text('description = """two\nlines"""')
    assert load_error(tmp_path, text).startswith("description:")


# --- types and values ---------------------------------------------------------------


def test_bool_is_not_a_number(tmp_path: Path) -> None:
    """controller.xi = true is refused: a boolean is not a number."""
    text = scenario_text(controller="xi = true")
    assert load_error(tmp_path, text).startswith("controller.xi: must be a number")


def test_string_is_not_a_number(tmp_path: Path) -> None:
    """timing.dt = "0.01" is refused naming timing.dt."""
    text = scenario_text(timing='dt = "0.01"')
    assert load_error(tmp_path, text).startswith("timing.dt: must be a number")


def test_integers_are_accepted_for_numbers(tmp_path: Path) -> None:
    """Integers are accepted where a number is expected and become floats."""
    path = write(tmp_path, scenario_text(controller="xi = 2\nu_max = 3", stop="residual_tol = 1"))
    s = load_scenario(str(path))
    assert s.params.xi == 2.0 and isinstance(s.params.u_max, float) and s.residual_tol == 1.0


@pytest.mark.parametrize(
    ("section", "body", "key"),
    [
        ("timing", "horizon = 10.0", "timing.horizon"),
        ("timing", "update_every = 1.5", "timing.update_every"),
        ("robots", "count = 5.0\nseed = 1", "robots.count"),
        ("robots", "count = 5\nseed = 1.0", "robots.seed"),
        ("robots", "count = 2\nseed = 1\nids = [0, 1.0]", "robots.ids"),
        ("timing", "horizon = true", "timing.horizon"),
    ],
)
def test_integer_keys_refuse_non_integers(
    tmp_path: Path, section: str, body: str, key: str
) -> None:
    """horizon, update_every, count, seed and ids must be integers."""
    message = load_error(tmp_path, scenario_text(**{section: body}))
    assert message.startswith(f"{key}:") and "integer" in message


@pytest.mark.parametrize(
    ("section", "body", "key"),
    [
        ("controller", "xi = nan", "controller.xi"),
        ("controller", "kappa = nan", "controller.kappa"),
        ("timing", "dt = nan", "timing.dt"),
        ("stop", "residual_tol = nan", "stop.residual_tol"),
        ("robots", "positions = [[0.5, nan], [0.2, 0.2]]", "robots.positions[0]"),
        ("region", "vertices = [[0, 0], [1, 0], [nan, 1]]", "region.vertices[2]"),
        ("region", "box = [0, 0, nan, 1]", "region.box"),
        ("density", 'kind = "uniform"\nweight = nan', "density.weight"),
    ],
)
def test_nan_is_refused_everywhere(tmp_path: Path, section: str, body: str, key: str) -> None:
    """nan is refused wherever a number is read, naming the key."""
    assert key in load_error(tmp_path, scenario_text(**{section: body}))


def test_inf_is_allowed_for_kappa_and_eps(tmp_path: Path) -> None:
    """controller.kappa = inf and controller.eps = inf drop those constraints."""
    path = write(tmp_path, scenario_text(controller="kappa = inf\neps = inf"))
    s = load_scenario(str(path))
    assert math.isinf(s.params.kappa) and math.isinf(s.params.eps)


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ("controller", "xi"),
        ("controller", "eta"),
        ("controller", "sigma"),
        ("controller", "u_max"),
        ("controller", "lloyd_gain"),
        ("timing", "dt"),
        ("timing", "duration"),
        ("stop", "residual_tol"),
    ],
)
def test_inf_is_refused_elsewhere(tmp_path: Path, section: str, key: str) -> None:
    """inf is refused for every number but kappa and eps."""
    message = load_error(tmp_path, scenario_text(**{section: f"{key} = inf"}))
    assert message.startswith(f"{section}.{key}: must be finite")


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ("controller", "xi"),
        ("controller", "eta"),
        ("controller", "sigma"),
        ("controller", "kappa"),
        ("controller", "eps"),
        ("controller", "u_max"),
        ("controller", "lloyd_gain"),
        ("timing", "dt"),
        ("timing", "duration"),
        ("stop", "residual_tol"),
    ],
)
@pytest.mark.parametrize("value", ["0", "-1", "-inf"])
def test_non_positive_is_refused(tmp_path: Path, section: str, key: str, value: str) -> None:
    """Weights, dt, duration and residual_tol must be > 0."""
    message = load_error(tmp_path, scenario_text(**{section: f"{key} = {value}"}))
    assert message.startswith(f"{section}.{key}:")


def test_negative_weight_message(tmp_path: Path) -> None:
    """controller.eta = -1 reads 'must be positive, got -1 (set a value > 0)'."""
    message = load_error(tmp_path, scenario_text(controller="eta = -1"))
    assert message == "controller.eta: must be positive, got -1 (set a value > 0)"


@pytest.mark.parametrize("horizon", [0, 1])
def test_horizon_below_two_is_refused(tmp_path: Path, horizon: int) -> None:
    """timing.horizon must be at least 2."""
    message = load_error(tmp_path, scenario_text(timing=f"horizon = {horizon}"))
    assert message.startswith("timing.horizon:")


@pytest.mark.parametrize("every", [0, 10, 11])
def test_update_every_outside_range_is_refused(tmp_path: Path, every: int) -> None:
    """timing.update_every must satisfy 1 <= m < horizon."""
    text = scenario_text(timing=f"horizon = 10\nupdate_every = {every}")
    assert load_error(tmp_path, text).startswith("timing.update_every:")


def test_duration_shorter_than_a_step_is_refused(tmp_path: Path) -> None:
    """timing.duration below dt would run no step and is refused."""
    text = scenario_text(timing="dt = 0.1\nduration = 0.01")
    assert load_error(tmp_path, text).startswith("timing.duration:")


def test_unknown_controller_kind_is_refused(tmp_path: Path) -> None:
    """controller.kind must be one of CONTROLLERS."""
    message = load_error(tmp_path, scenario_text(controller='kind = "pid"'))
    assert message.startswith("controller.kind:") and "drhcc" in message


def test_unknown_qp_form_is_refused(tmp_path: Path) -> None:
    """controller.qp_form must be one of QP_FORMS."""
    message = load_error(tmp_path, scenario_text(controller='qp_form = "banded"'))
    assert message.startswith("controller.qp_form:") and "sparse" in message


# --- region and density ---------------------------------------------------------------


def test_non_convex_region_is_refused(tmp_path: Path) -> None:
    """A non-convex polygon is refused with the region error behind 'region:'."""
    text = scenario_text(region="vertices = [[0, 0], [1, 0], [0.5, 0.2], [1, 1], [0, 1]]")
    message = load_error(tmp_path, text)
    assert message.startswith("region:") and "not convex" in message


def test_degenerate_region_is_refused(tmp_path: Path) -> None:
    """A polygon of zero area is refused behind 'region:'."""
    text = scenario_text(region="vertices = [[0, 0], [1, 1], [2, 2]]")
    message = load_error(tmp_path, text)
    assert message.startswith("region:") and "zero area" in message


@pytest.mark.parametrize("body", ["", "box = [0, 0, 1, 1]\nvertices = [[0, 0], [1, 0], [0, 1]]"])
def test_region_needs_exactly_one_form(tmp_path: Path, body: str) -> None:
    """[region] takes exactly one of vertices or box."""
    assert load_error(tmp_path, scenario_text(region=body)).startswith("region:")


@pytest.mark.parametrize("box", ["[0, 0, 1]", "[1, 0, 0, 1]", "[0, 0, 1, true]"])
def test_bad_box_is_refused(tmp_path: Path, box: str) -> None:
    """region.box must be [xmin, ymin, xmax, ymax] with xmax > xmin, ymax > ymin."""
    assert load_error(tmp_path, scenario_text(region=f"box = {box}")).startswith("region.box:")


def test_bad_vertex_is_refused(tmp_path: Path) -> None:
    """A vertex that is not an [x, y] pair is refused naming its index."""
    text = scenario_text(region="vertices = [[0, 0], [1, 0, 3], [0, 1]]")
    assert load_error(tmp_path, text).startswith("region.vertices[1]:")


def test_density_errors_are_wrapped(tmp_path: Path) -> None:
    """A density error becomes a ScenarioError naming the density key."""
    assert "density.kind" in load_error(tmp_path, scenario_text(density='kind = "spiral"'))
    text = scenario_text(density='kind = "line"\nk = -4')
    assert "density.k" in load_error(tmp_path, text)


# --- robots -------------------------------------------------------------------------


def test_robot_outside_region_is_refused(tmp_path: Path) -> None:
    """A start outside the region is refused naming its index and coordinates."""
    text = scenario_text(robots="positions = [[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [1.2, 0.5]]")
    message = load_error(tmp_path, text)
    assert message.startswith("robots.positions[3]: (1.2, 0.5) is outside the region")


def test_coincident_robots_are_refused(tmp_path: Path) -> None:
    """Two robots at the same point are refused naming both indices."""
    text = scenario_text(robots="positions = [[0.1, 0.1], [0.5, 0.5], [0.3, 0.3], [0.5, 0.5]]")
    message = load_error(tmp_path, text)
    assert "robots.positions[1]" in message and "robots.positions[3]" in message


def test_duplicate_ids_are_refused(tmp_path: Path) -> None:
    """Duplicate robot ids are refused naming robots.ids and the id."""
    text = scenario_text(robots="count = 3\nseed = 1\nids = [4, 7, 4]")
    message = load_error(tmp_path, text)
    assert message.startswith("robots.ids: id 4 appears twice")


def test_negative_id_is_refused(tmp_path: Path) -> None:
    """A negative robot id is refused naming its index."""
    text = scenario_text(robots="count = 2\nseed = 1\nids = [0, -1]")
    assert load_error(tmp_path, text).startswith("robots.ids[1]:")


def test_ids_must_match_robot_count(tmp_path: Path) -> None:
    """robots.ids must have one id per robot."""
    text = scenario_text(robots="count = 3\nseed = 1\nids = [0, 1]")
    assert load_error(tmp_path, text).startswith("robots.ids:")


def test_given_ids_are_kept(tmp_path: Path) -> None:
    """Explicit ids are kept in the order given."""
    path = write(tmp_path, scenario_text(robots="count = 3\nseed = 1\nids = [9, 2, 5]"))
    assert load_scenario(str(path)).ids == (9, 2, 5)


@pytest.mark.parametrize("count", [0, -3])
def test_count_below_one_is_refused(tmp_path: Path, count: int) -> None:
    """robots.count must be at least 1."""
    text = scenario_text(robots=f"count = {count}\nseed = 1")
    assert load_error(tmp_path, text).startswith("robots.count:")


def test_count_must_match_positions(tmp_path: Path) -> None:
    """robots.count, when given with positions, must equal their number."""
    text = scenario_text(robots="count = 3\npositions = [[0.1, 0.1], [0.2, 0.2]]")
    assert load_error(tmp_path, text).startswith("robots.count:")


def test_random_start_needs_a_seed(tmp_path: Path) -> None:
    """robots.count without seed or positions is refused naming robots.seed."""
    assert load_error(tmp_path, scenario_text(robots="count = 4")).startswith("robots.seed:")


def test_seed_with_positions_is_refused(tmp_path: Path) -> None:
    """robots.seed with explicit positions is refused (it would be ignored)."""
    text = scenario_text(robots="seed = 1\npositions = [[0.1, 0.1], [0.2, 0.2]]")
    assert load_error(tmp_path, text).startswith("robots.seed:")


def test_negative_seed_is_refused(tmp_path: Path) -> None:
    """robots.seed must be non-negative."""
    text = scenario_text(robots="count = 4\nseed = -1")
    assert load_error(tmp_path, text).startswith("robots.seed:")


def test_no_robots_is_refused(tmp_path: Path) -> None:
    """[robots] with neither count nor positions is refused."""
    assert load_error(tmp_path, scenario_text(robots="")).startswith("robots:")


def test_random_positions_are_repeatable_and_apart() -> None:
    """Random starts depend only on the seed, lie in S and are >= 1e-3 diam apart."""
    s = load_scenario("hexagon-mixture-12")
    a = random_positions(s.region, 200, 7)
    b = random_positions(s.region, 200, 7)
    assert np.array_equal(a, b) and not np.array_equal(a, random_positions(s.region, 200, 8))
    assert np.all(s.region.contains(a, tol=0.0))
    d = np.linalg.norm(a[:, None] - a[None], axis=-1)
    assert np.min(d[~np.eye(200, dtype=bool)]) >= 1e-3 * s.region.diameter


# --- overrides ------------------------------------------------------------------------


def test_controller_override(tmp_path: Path) -> None:
    """controller= replaces controller.kind and is validated like it."""
    path = write(tmp_path, scenario_text())
    assert load_scenario(str(path), controller="lloyd").params.kind == "lloyd"
    with pytest.raises(ScenarioError, match=r"^controller\.kind:"):
        load_scenario(str(path), controller="pid")


def test_duration_override(tmp_path: Path) -> None:
    """duration= replaces timing.duration and is validated like it."""
    path = write(tmp_path, scenario_text())
    assert load_scenario(str(path), duration=2.5).duration == 2.5
    with pytest.raises(ScenarioError, match=r"^timing\.duration:"):
        load_scenario(str(path), duration=-1.0)


def test_overrides_apply_without_optional_tables(tmp_path: Path) -> None:
    """Overrides work when [controller] and [timing] are absent."""
    path = write(tmp_path, scenario_text(controller=None, timing=None))
    s = load_scenario(str(path), controller="crhcc", duration=0.5)
    assert s.params.kind == "crhcc" and s.duration == 0.5


def test_scenario_from_table_keeps_tables() -> None:
    """scenario_from_table keeps the density table and the whole table as given."""
    table = {
        "region": {"box": [0, 0, 2, 1]},
        "density": {"kind": "gaussian", "center": [1, 0.5], "k": 2},
        "robots": {"positions": [[0.5, 0.5], [1.5, 0.5]], "ids": [3, 1]},
    }
    s = scenario_from_table(table, "inline")
    assert s.table is table and s.density_table is table["density"]
    assert s.name == "inline" and s.ids == (3, 1)
