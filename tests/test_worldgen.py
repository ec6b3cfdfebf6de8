"""Generated worlds: the reachability check, the seeded generator, `sguide worlds`, the shipped
named worlds and held-out set, and `--world random` in the env (real pybullet)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pybullet as p
import pytest

from sguide.common.config import SimConfig
from sguide.common.sim import TurtlebotEnv, sample_goal
from sguide.common.sim.occupancy import (
    flood_fill,
    occupancy,
    passage_radius,
    world_problems,
)
from sguide.common.sim.resolve import resolve_world
from sguide.common.sim.world import (
    ROBOT_RADIUS,
    WORLDS_DIR,
    Box,
    World,
    load_world,
    world_files,
    world_folder,
    world_to_toml,
)
from sguide.common.sim.worldgen import (
    HELD_OUT_SEEDS,
    TRAIN_SEEDS,
    GenParams,
    WorldGenError,
    generate_world,
    world_seeds,
)

CLEARANCE = GenParams().clearance
NAMED = ("corridor", "office", "cluttered", "warehouse")


def _room(*boxes: Box, size=(6.0, 4.0)) -> World:
    return World(
        name="t",
        source="<test>",
        arena_size=size,
        boxes=boxes,
        start=(0.0, 0.0),
        start_yaw=None,
        exclude_center=0.5,
        clearance=0.3,
        sensor="laser",
    )


def _wall_with_gap(gap: float) -> World:
    """A wall across the room at x = 1.5 with one gap of `gap` m centred on y = 0."""
    piece = (4.0 - gap) / 2
    return _room(
        Box(center=(1.5, 2.0 - piece / 2), size=(0.1, piece)),
        Box(center=(1.5, -2.0 + piece / 2), size=(0.1, piece)),
    )


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sguide.cli", "worlds", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


# ----------------------------------------------------------------------------- the check


def test_grid_distance_equals_the_worlds_own_distance_at_cell_centres():
    world = _room(Box(center=(1.0, 0.5), size=(0.8, 0.4), yaw=0.7), Box((-2, -1), (0.5, 1.5)))
    grid = occupancy(world)
    rng = np.random.default_rng(0)
    for _ in range(200):
        r, c = int(rng.integers(len(grid.ys))), int(rng.integers(len(grid.xs)))
        expect = world.obstacle_distance(float(grid.xs[c]), float(grid.ys[r]))
        assert grid.distance[r, c] == pytest.approx(expect, abs=1e-9)


def test_a_gap_is_passable_exactly_when_it_is_two_radii_plus_clearance_wide():
    need = 2 * ROBOT_RADIUS + CLEARANCE
    assert world_problems(_wall_with_gap(need + 0.1), CLEARANCE) == []
    problems = world_problems(_wall_with_gap(need - 0.05), CLEARANCE)
    assert len(problems) == 1 and "not reachable" in problems[0] and "0.452" in problems[0]
    # A closed wall cuts the far side off altogether.
    closed = _room(Box(center=(1.5, 0.0), size=(0.1, 4.0)))
    assert "not reachable" in world_problems(closed, CLEARANCE)[0]


def test_start_without_room_and_goals_without_space_are_reported():
    boxed_in = _room(Box(center=(0.3, 0.0), size=(0.2, 0.2)))
    assert any(p.startswith("start.pose") for p in world_problems(boxed_in, CLEARANCE))
    tight_goals = replace(_room(), clearance=0.2)  # below the robot's 0.226 m
    assert any(p.startswith("goals.clearance") for p in world_problems(tight_goals, CLEARANCE))
    no_area = replace(_room(size=(3.0, 3.0)), exclude_center=1.3)
    problems = world_problems(no_area, CLEARANCE, min_goal_area=1.0)
    assert any("m² of allowed goals, needs >= 1" in p for p in problems)


def test_flood_fill_follows_a_winding_path_and_stops_at_walls():
    free = np.zeros((7, 7), dtype=bool)
    free[1, 1:6] = free[1:6, 5] = free[5, 1:6] = True  # a U-shaped corridor
    free[3, 1:4] = True  # an island not joined to it
    reached = flood_fill(free, (1, 1))
    assert reached[5, 1] and reached.sum() == 5 + 4 + 4
    assert not reached[3, 1:4].any()
    assert not flood_fill(free, (0, 0)).any()  # seed in a wall


# ----------------------------------------------------------------------------- the generator


def test_same_seed_same_world_other_seed_other_world():
    a, b = generate_world(7), generate_world(7)
    assert a == b
    assert generate_world(8).world.boxes != a.world.boxes
    assert world_seeds(3, 5) == world_seeds(3, 5) and world_seeds(3, 5) != world_seeds(4, 5)


@pytest.mark.parametrize("kind", ["boxes", "rooms", "corridor", "aisles"])
def test_generated_worlds_are_valid_reachable_and_keep_their_clearance(kind):
    params = GenParams(kinds=(kind,))
    need = passage_radius(params.clearance)
    for seed in range(8):
        g = generate_world(seed, params)
        w = g.world
        assert g.kind == kind and w.sensor == "laser" and w.start == (0.0, 0.0)
        assert params.arena_min * (1.2 if kind == "corridor" else 1.0) - 1e-6 <= max(w.arena_size)
        assert w.obstacle_distance(0.0, 0.0) >= need + 0.3  # room to turn at the start
        assert w.clearance == params.goal_clearance
        assert world_problems(w, params.clearance, params.min_goal_area) == []
        # Goals the env samples lie in the start's flood-filled region.
        grid = occupancy(w)
        reached = flood_fill(grid.distance >= need, grid.cell_of(0.0, 0.0))
        rng = np.random.default_rng(seed)
        for _ in range(20):
            gx, gy = sample_goal(w, rng)
            assert reached[grid.cell_of(gx, gy)]


def test_every_doorway_is_at_least_two_radii_plus_clearance_wide():
    params = GenParams(kinds=("rooms",))
    need = 2 * ROBOT_RADIUS + params.clearance
    doors = 0
    for seed in range(10):
        g = generate_world(seed, params)
        for door in g.doorways:
            doors += 1
            assert door.width >= need
            # The gap in the wall, measured from the world's own boxes: nothing intrudes.
            assert g.world.obstacle_distance(*door.center) == pytest.approx(
                door.width / 2, abs=2e-3
            )
    assert doors >= 10


def test_impossible_parameters_are_refused_never_sampled():
    # A 3 m arena with |x|, |y| < 1.2 excluded leaves no goal the robot fits at.
    params = GenParams(arena_min=3.0, arena_max=3.0, kinds=("boxes",), box_max=1.0)
    params = replace(params, exclude_center=1.2)
    with pytest.raises(WorldGenError, match=r"seed 5: no valid world .* goals"):
        generate_world(5, params)


@pytest.mark.parametrize(
    "change, name",
    [
        ({"door_min": 0.3}, "door_min"),
        ({"arena_min": 1.0}, "arena_min"),
        ({"arena_max": 4.0}, "arena_max"),
        ({"max_boxes": -1}, "max_boxes"),
        ({"kinds": ("boxes", "maze")}, "kinds"),
        ({"goal_clearance": 0.1}, "goal_clearance"),
        ({"clearance": float("nan")}, "clearance"),
    ],
)
def test_parameters_out_of_range_are_refused_by_name(change, name):
    with pytest.raises(WorldGenError, match=rf"^{name} = "):
        generate_world(0, replace(GenParams(), **change))


def test_world_file_text_reads_back_as_the_same_world(tmp_path):
    g = generate_world(11)
    path = tmp_path / "w.toml"
    path.write_text(world_to_toml(g.world, "a header\nline two"))
    back = load_world(path)
    assert replace(back, source=g.world.source) == g.world
    assert path.read_text().startswith("# a header\n# line two\n")


# ----------------------------------------------------------------------------- sguide worlds


def test_generate_writes_the_same_files_for_the_same_arguments(tmp_path):
    r = _cli("generate", "--count", "3", "--seed", "4", "--out", str(tmp_path / "a"))
    assert r.returncode == 0, r.stderr
    _cli("generate", "--count", "3", "--seed", "4", "--out", str(tmp_path / "b"))
    a, b = world_files(tmp_path / "a"), world_files(tmp_path / "b")
    assert [f.name for f in a] == [f.name for f in b] and len(a) == 3
    assert all(x.read_text() == y.read_text() for x, y in zip(a, b, strict=True))
    for f in a:
        seed = int(f.stem.removeprefix("gen-"))
        assert TRAIN_SEEDS[0] <= seed < TRAIN_SEEDS[1]
        assert world_problems(load_world(f), CLEARANCE) == []
    assert "--held-out" in _cli("generate", "--help").stdout


@pytest.mark.parametrize(
    "args, named",
    [
        (["--count", "0"], "--count"),
        (["--count", "2", "--door-min", "0.3"], "door_min"),
        (["--count", "2", "--max-boxes", "500"], "max_boxes"),
        (["--count", "2", "--kinds", "boxes,maze"], "kinds"),
        (["--count", "2", "--seed", "-1"], "--seed"),
    ],
)
def test_generate_refuses_a_parameter_out_of_range_naming_it(tmp_path, args, named):
    full = ["generate", "--seed", "0", "--out", str(tmp_path / "o"), *args]
    r = _cli(*full)
    assert r.returncode == 2 and named in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()  # refused before anything is written


def test_check_names_the_bad_file_and_its_problem(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text(world_to_toml(_wall_with_gap(0.8)))
    shut = tmp_path / "shut.toml"
    shut.write_text(world_to_toml(_wall_with_gap(0.2)))
    r = _cli("check", str(tmp_path))
    assert r.returncode == 1
    assert f"{good}: ok" in r.stdout and f"{shut}: goals:" in r.stdout
    broken = tmp_path / "broken.toml"
    broken.write_text(good.read_text().replace("[arena]", "[arena]\nsize_typo = 1"))
    r = _cli("check", str(broken))
    assert r.returncode == 2 and "broken.toml" in r.stderr and "arena.size_typo" in r.stderr


# ----------------------------------------------------------------------------- shipped worlds


@pytest.mark.parametrize("name", NAMED)
def test_shipped_named_worlds_pass_the_generators_check(name):
    w = resolve_world(name)
    assert w.name == name and w.sensor == "laser"
    assert world_problems(w, CLEARANCE, min_goal_area=2.0) == []


def test_office_rooms_connect_only_through_its_doorways():
    w = resolve_world("office")
    assert world_problems(w, CLEARANCE) == []
    # Close the doorways: parts of the office are then out of reach.
    walls = [Box(center=(1.5, 0.0), size=(0.1, 8.0)), Box(center=(0.0, 1.0), size=(10.0, 0.1))]
    closed = replace(w, boxes=w.boxes + tuple(walls))
    assert "not reachable" in world_problems(closed, CLEARANCE)[0]


def test_held_out_set_is_the_documented_command_output_and_outside_the_training_space(tmp_path):
    shipped = world_files(WORLDS_DIR / "heldout")
    assert len(shipped) == 20
    classic = ["--kinds", "boxes,rooms,corridor,aisles"]
    r = _cli(
        "generate",
        "--held-out",
        "--count",
        "20",
        "--seed",
        "0",
        *classic,
        "--out",
        str(tmp_path / "h"),
    )
    assert r.returncode == 0, r.stderr
    regenerated = world_files(tmp_path / "h")
    assert [f.name for f in regenerated] == [f.name for f in shipped]
    assert all(a.read_text() == b.read_text() for a, b in zip(regenerated, shipped, strict=True))
    for f in shipped:
        seed = int(f.stem.removeprefix("gen-"))
        assert HELD_OUT_SEEDS[0] <= seed < HELD_OUT_SEEDS[1] and seed >= TRAIN_SEEDS[1]


# ----------------------------------------------------------------------------- --world random


def _episode(env: TurtlebotEnv, seed: int) -> str:
    env.reset(seed=seed)
    for _ in range(3):
        _, _, terminated, truncated, _ = env.step(np.array([0.3, 0.2]))
        if terminated or truncated:
            break
    return env.world.name


def test_random_worlds_switch_every_few_episodes_without_leaking_bodies():
    env = TurtlebotEnv(config=SimConfig(world="random", world_every=2))
    try:
        bodies = p.getNumBodies(physicsClientId=env.client)
        names = [_episode(env, seed) for seed in range(8)]
        assert names[0::2] == names[1::2]  # two episodes per world
        assert len(set(names)) == 4
        for name in names:
            seed = int(name.removeprefix("gen-"))
            assert TRAIN_SEEDS[0] <= seed < TRAIN_SEEDS[1]
        assert p.getNumBodies(physicsClientId=env.client) == bodies
        # resetSimulation frees the old world's shapes too: new ids start over.
        shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.1, physicsClientId=env.client)
        assert shape < 64
        obs, _ = env.reset(seed=100)
        assert obs.shape == (124,) and env.layout.dim == 124
    finally:
        env.close()


def test_each_actor_seed_draws_its_own_worlds_and_a_seed_repeats_them():
    cfg = SimConfig(world="random", world_every=1)
    a, b, c = (TurtlebotEnv(config=cfg) for _ in range(3))
    try:
        seeds_a, seeds_b = [1, 2, 3], [11, 12, 13]
        names_a = [_episode(a, s) for s in seeds_a]
        assert [_episode(b, s) for s in seeds_b] != names_a
        assert [_episode(c, s) for s in seeds_a] == names_a
    finally:
        for env in (a, b, c):
            env.close()


def test_a_reset_with_a_given_goal_keeps_the_world_and_depth_worlds_are_refused():
    env = TurtlebotEnv(config=SimConfig(world="random", world_every=1))
    try:
        env.reset(seed=1)
        first = env.world.name
        env.reset(seed=2, options={"goal": (2.5, 0.0)})
        assert env.world.name == first and env.goal == (2.5, 0.0)
        with pytest.raises(ValueError, match="gazebo.*depth sensor"):
            env.set_world("gazebo")
    finally:
        env.close()


def test_heldout_names_the_shipped_set_and_a_folder_names_itself(tmp_path):
    assert world_folder("heldout") == WORLDS_DIR / "heldout"
    assert world_folder(tmp_path) == tmp_path
    assert world_folder("stage") is None and world_folder(tmp_path / "none") is None


@pytest.mark.slow
def test_train_with_world_random_runs_and_records_it(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sguide.cli",
            "train",
            "--quiet",
            "--world",
            "random",
            "--steps",
            "300",
            "--out",
            str(out),
            "--set",
            "train.eval_episodes=2",
            "--set",
            "sim.world_every=1",
            "--set",
            "viz.sink=off",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    from sguide.common.policy_file import load_policy_file

    _, cfg = load_policy_file(out / "policy.safetensors", [])
    assert cfg.sim.world == "random" and cfg.sim.world_every == 1
    from sguide.common.config import RANDOM_WORLD_DEFAULTS

    assert cfg.ddpg.hidden == RANDOM_WORLD_DEFAULTS["ddpg.hidden"]  # the CLI applied them


# ----------------------------------------------------------------------------- field kinds


@pytest.mark.parametrize("kind", ["field", "field-rooms", "field-aisles"])
def test_field_worlds_are_seeded_and_every_goal_is_reachable_through_their_passage(kind):
    params = GenParams(kinds=(kind,))
    for seed in range(8):
        g = generate_world(seed, params)
        assert g == generate_world(seed, params)  # same seed, same world
        w = g.world
        assert g.kind == kind and w.sensor == "laser"
        # The way through is drawn per world, from 2 robot diameters up.
        assert 4 * ROBOT_RADIUS <= params.field_passage_min <= g.passage
        assert g.passage <= params.field_passage_max
        need = g.passage / 2
        assert w.clearance >= need  # a goal is a place the robot fits through the field
        grid = occupancy(w)
        reached = flood_fill(grid.distance >= need, grid.cell_of(*w.start))
        rng = np.random.default_rng(seed)
        for _ in range(30):
            gx, gy = sample_goal(w, rng)
            assert w.is_goal_allowed(gx, gy) and reached[grid.cell_of(gx, gy)], (seed, gx, gy)
        # The clutter: small obstacles of 0.1-0.4 m sides, or 3-7 cm legs of chairs and
        # tables, at any yaw.
        clutter = [b for b in w.boxes if max(b.size) <= params.field_obstacle_max + 1e-3]
        assert len(clutter) >= (5 if kind == "field" else 2)  # aisles: a little clutter
        for b in clutter:
            leg = 0.03 - 1e-3 <= b.size[0] == b.size[1] <= 0.07 + 1e-3
            assert leg or min(b.size) >= params.field_obstacle_min - 1e-3, b
        assert len({round(b.yaw, 2) for b in clutter}) > len(clutter) // 8


def test_field_crossing_puts_the_goals_beyond_the_field_and_density_follows_its_range():
    crossings = 0
    for seed in range(12):
        g = generate_world(seed, GenParams(kinds=("field",)))
        assert g.field is not None
        x0, y0, x1, y1 = g.field
        w = g.world
        area = w.goal_area
        # The start lies outside the field, on one side of it.
        sx, sy = w.start
        assert not (x0 <= sx <= x1 and y0 <= sy <= y1)
        if area is not None and (area[0] >= x1 or area[1] >= y1 or area[2] <= x0 or area[3] <= y0):
            crossings += 1  # every goal beyond the field: crossing it is the task
        assert 0.6 * 0.3 * 0.8 <= g.field_density <= 2.5 + 0.05
    assert crossings >= 5
    clutter = GenParams(kinds=("field",), field_forest=0.0)
    dense = replace(clutter, field_density_min=2.0, field_density_max=2.0)
    sparse = replace(clutter, field_density_min=0.3, field_density_max=0.3)
    for seed in range(4):
        d, s = generate_world(seed, dense), generate_world(seed, sparse)
        assert d.field_density > 3 * s.field_density
        assert s.field_density <= 0.3 + 0.05


@pytest.mark.parametrize(
    "change, name",
    [
        ({"field_density_min": 0.0}, "field_density_min"),
        ({"field_density_max": 9.0}, "field_density_max"),
        ({"field_obstacle_min": 0.01}, "field_obstacle_min"),
        ({"field_obstacle_max": 3.0}, "field_obstacle_max"),
        ({"field_passage_min": 0.4}, "field_passage_min"),
        ({"field_passage_max": 0.5}, "field_passage_max"),
        ({"field_spacing": -0.1}, "field_spacing"),
        ({"field_furniture": 1.5}, "field_furniture"),
        ({"field_forest": -0.5}, "field_forest"),
    ],
)
def test_field_parameters_out_of_range_are_refused_by_name(change, name):
    with pytest.raises(WorldGenError, match=rf"^{name} = "):
        generate_world(0, replace(GenParams(kinds=("field",)), **change))


def test_a_field_with_no_way_wide_enough_is_refused_never_sampled():
    # A 4 m arena cannot keep a 2 m way through a dense field and goals 1 m from everything.
    params = GenParams(
        kinds=("field",),
        arena_min=3.0,
        arena_max=3.0,
        box_max=1.0,
        exclude_center=0.0,
        field_passage_min=2.0,
        field_passage_max=2.0,
        field_density_min=3.0,
        field_density_max=3.0,
    )
    with pytest.raises(WorldGenError, match=r"seed 3: no valid world"):
        generate_world(3, params)


def test_goal_area_limits_goals_and_reads_back_from_the_file(tmp_path):
    g = generate_world(2, GenParams(kinds=("field",)))
    path = tmp_path / "f.toml"
    path.write_text(world_to_toml(g.world))
    back = load_world(path)
    assert replace(back, source=g.world.source) == g.world
    w = replace(_room(), goal_area=(1.0, -2.0, 3.0, 2.0))
    rng = np.random.default_rng(0)
    goals = [sample_goal(w, rng) for _ in range(50)]
    assert all(1.0 <= x <= 3.0 - w.clearance for x, _ in goals)
    assert not w.is_goal_allowed(-2.0, 0.0) and w.is_goal_allowed(2.0, 0.0)


def test_held_out_field_set_is_the_documented_command_output(tmp_path):
    shipped = world_files(WORLDS_DIR / "heldout-field")
    assert len(shipped) == 60
    args = ["--held-out", "--kind", "field", "--count", "60", "--seed", "1"]
    r = _cli("generate", *args, "--out", str(tmp_path / "f"))
    assert r.returncode == 0, r.stderr
    regenerated = world_files(tmp_path / "f")
    assert [f.name for f in regenerated] == [f.name for f in shipped]
    assert all(a.read_text() == b.read_text() for a, b in zip(regenerated, shipped, strict=True))
    for f in shipped:
        assert "kind field" in f.read_text().splitlines()[0]
        assert int(f.stem.removeprefix("gen-")) >= HELD_OUT_SEEDS[0]
