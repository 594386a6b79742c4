"""Issue 17's scenes beyond the street: the crowd, clutter and doorway layouts, their checks, the
speed family, the composer turned to each seed's element motions, and closed loops on exact
primitives (references: the closed forms of MATH.md section 4, never the learner)."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import scenarios as S
from hjb_jax.checks import ConfigError
from hjb_jax.compose.composer import compose_step, make_composer
from hjb_jax.compose.family import exact_family, speed_family
from hjb_jax.compose.spec import ElementSpec
from hjb_jax.element.geometry import Circle, Rectangle
from hjb_jax.primitive.exact import exact_primitive
from hjb_jax.reference import exact as ref
from hjb_jax.scenarios.field import element_specs as field_element_specs

KEYS = jax.random.split(jax.random.PRNGKey(3), 64)


def _worlds(scene):
    return jax.vmap(lambda k: S.initial_world(scene, k))(KEYS)


# ----------------------------------------------------------------------------- layouts
def test_crowd_spawns_keep_their_gap_and_walk_across_in_range():
    cfg = S.Crowd(n_people=10)
    scene = S.field_scene(cfg)
    w = _worlds(scene)
    P, H, V = (np.asarray(a) for a in w)
    R = cfg.arena_radius
    assert np.allclose(np.linalg.norm(P, axis=-1), R, atol=1e-4)
    for point in (cfg.start, cfg.goal):
        assert np.linalg.norm(P - np.asarray(point), axis=-1).min() >= cfg.spawn_gap - 1e-4
    speed = np.linalg.norm(V, axis=-1)
    assert speed.min() >= 0.4 - 1e-5 and speed.max() <= 0.9 + 1e-5 and np.ptp(speed) > 0.3
    # velocity along the heading, aimed across: within direction_noise of the centre direction
    assert np.allclose(V, speed[..., None] * np.stack([np.cos(H), np.sin(H)], -1), atol=1e-5)
    inward = -P / R
    cosang = np.sum(inward * V / speed[..., None], -1)
    assert cosang.min() >= math.cos(cfg.direction_noise) - 1e-4
    # both spawn arcs are used
    assert (P[..., 0] > 0).any() and (P[..., 0] < 0).any()


def _boundary(shape, pos, heading, n=64):
    b = np.asarray(shape.boundary_points(n), float)
    c, s = math.cos(heading), math.sin(heading)
    return b @ np.array([[c, s], [-s, c]]) + pos


def test_clutter_obstacles_keep_the_passage_and_stay_in_the_region():
    cfg = S.Clutter()
    scene = S.field_scene(cfg)
    w = _worlds(scene)
    P, H = np.asarray(w.positions), np.asarray(w.headings)
    shapes = [scene.shapes[k] for k in scene.owner]
    x0, y0, x1, y1 = cfg.region
    worst = np.inf
    for b in range(8):
        pts = [_boundary(shapes[j], P[b, j], float(H[b, j])) for j in range(scene.n_cars)]
        for j, pj in enumerate(pts):
            assert pj[:, 0].min() >= x0 - 1e-4 and pj[:, 0].max() <= x1 + 1e-4
            assert pj[:, 1].min() >= y0 - 1e-4 and pj[:, 1].max() <= y1 + 1e-4
            for k in range(j + 1, len(pts)):
                worst = min(worst, np.min(np.linalg.norm(pj[:, None] - pts[k][None], axis=-1)))
        # 15 obstacles in 18 cells, each cell at most once
        cells = np.round((P[b] - np.array([x0, y0])) / np.array([(x1 - x0) / 6, (y1 - y0) / 3]) - 0.5)
        assert len({tuple(c) for c in cells}) == scene.n_cars
    assert worst >= cfg.passage - 1e-3
    assert np.ptp(H) > 3.0  # rotated


def test_doorway_person_walks_through_the_door():
    cfg = S.Doorway()
    scene = S.field_scene(cfg)
    w = _worlds(scene)
    P, V = np.asarray(w.positions), np.asarray(w.velocities)
    walls = P[:, :2]
    assert np.allclose(walls[:, :, 1], cfg.wall_y) and np.allclose(np.abs(walls[:, :, 0]), 0.5 * cfg.door_width + 2.0)
    assert np.all(np.abs(P[:, 2, 0]) <= cfg.person_offset + 1e-6)
    assert np.all((P[:, 2, 1] >= 7.0 - 1e-6) & (P[:, 2, 1] <= 8.5 + 1e-6))
    assert np.all(V[:, :2] == 0) and np.all(V[:, 2, 0] == 0)
    assert np.all((-V[:, 2, 1] >= 0.5 - 1e-6) & (-V[:, 2, 1] <= 0.7 + 1e-6))


@pytest.mark.parametrize("cfg, field, match", [
    (S.Crowd(person_radius=-0.3), "person_radius", "> 0"),
    (S.Crowd(spawn_gap=0.5), "spawn_gap", "would start on the agent"),
    (S.Crowd(speed_range=[0.9, 0.4]), "speed_range", "lo <= hi"),
    (S.Clutter(grid=[12, 6]), "grid", "cannot hold obstacles"),
    (S.Clutter(start=[0.0, 2.0]), "start", "obstacle could be placed on the agent"),
    (S.Clutter(goal=[0.0, 7.0]), "goal", "cover the goal"),
    (S.Clutter(obstacle_shapes=[{"kind": "circle", "radius": -1.0}]), "obstacle_shapes[0]", "radius"),
    (S.Clutter(obstacle_shapes=[{"kind": "blob"}]), "obstacle_shapes[0].kind", "rectangle, circle or polygon"),
    (S.Clutter(obstacle_shapes=[{"kind": "circle", "radius": 0.3, "width": 1.0}]), "obstacle_shapes[0]", "unknown key"),
    (S.Clutter(n_obstacles=40), "grid", "fewer than n_obstacles"),
    (S.Doorway(wall_size=[4.0, -0.4]), "wall_size[1]", "> 0"),
    (S.Doorway(person_offset=0.6), "person_offset", "through the door"),
    (S.Doorway(person_start=[5.0, 6.0]), "person_start", "above the walls"),
    (S.Doorway(start=[0.0, 6.0]), "start", "below the walls"),
    (S.Doorway(goal=[0.0, 0.2]), "start", "goal square"),
])
def test_scene_checks_name_the_field(cfg, field, match):
    with pytest.raises(ConfigError, match=r"scenario\.") as e:
        S.field_scene(cfg)
    msg = str(e.value)
    assert f"scenario.{field}" in msg and match in msg, msg
    assert "\n" not in msg


# ----------------------------------------------------------------------------- speed family
def _ring(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    r, a = rng.uniform(0.35, 4.5, n), rng.uniform(-np.pi, np.pi, n)
    return jnp.asarray(np.c_[r * np.cos(a), r * np.sin(a)], jnp.float32)


def test_speed_family_interpolates_to_the_exact_moving_value():
    """Members exact at 0.4, 0.6 and 0.8; at the speeds between, the rule's V is within 0.5% (RMSE,
    relative) of Eq. (9) at that speed, and equal to a member at its own speed."""
    c = Circle(0.3)
    fam = speed_family([exact_primitive(c, velocity=(s, 0.0)) for s in (0.8, 0.4, 0.6)])  # any order
    assert np.allclose(np.asarray(fam.speeds), [0.4, 0.6, 0.8])
    x = _ring(600)
    fam_vp = jax.jit(lambda x, s: fam.value_policy(x, s))
    eq9 = jax.jit(lambda x, s: ref.exact_moving(c, jnp.stack([s, 0.0]), 0.5, x))
    for s in (0.4, 0.5, 0.6, 0.7, 0.8):
        V, U = fam_vp(x, jnp.full(x.shape[0], s, jnp.float32))
        Ve, Ue = eq9(x, jnp.float32(s))
        rel = float(jnp.sqrt(jnp.mean((V - Ve) ** 2) / jnp.mean(Ve ** 2)))
        assert rel <= (1e-6 if s in (0.4, 0.6, 0.8) else 5e-3), (s, rel)
        cos = np.sum(np.asarray(U) * np.asarray(Ue), 1) / np.linalg.norm(U, axis=1) / np.linalg.norm(Ue, axis=1)
        assert cos.mean() >= 0.999, (s, cos.mean())
    # a mixed batch: each point at its own speed
    sp = jnp.asarray(np.random.default_rng(1).uniform(0.4, 0.8, x.shape[0]), jnp.float32)
    V, _ = fam_vp(x, sp)
    Ve = jax.jit(jax.vmap(lambda xi, si: eq9(xi[None], si)[0][0]))(x, sp)
    assert float(jnp.sqrt(jnp.mean((V - Ve) ** 2) / jnp.mean(Ve ** 2))) <= 5e-3


def test_exact_family_is_eq9_at_each_speed():
    c = Circle(0.3)
    fam = exact_family(c, (0.4, 0.9))
    x = _ring(300)
    for s in (0.4, 0.65, 0.9):
        V, U = fam.value_policy(x, jnp.full(x.shape[0], s, jnp.float32))
        Ve, Ue = ref.exact_moving(c, jnp.asarray([s, 0.0], jnp.float32), 0.5, x)
        assert np.allclose(V, Ve, atol=1e-5) and np.allclose(U, Ue, atol=1e-4)


def test_speed_family_refuses_what_it_cannot_serve():
    c = Circle(0.3)
    with pytest.raises(ValueError, match=r"people\[1\].*\+x"):
        speed_family([exact_primitive(c, velocity=(0.4, 0.0)), exact_primitive(c)], name="people")
    with pytest.raises(ValueError, match=r"people\[1\].*shape"):
        speed_family([exact_primitive(c, velocity=(0.4, 0.0)), exact_primitive(Circle(0.5), velocity=(0.6, 0.0))],
                     name="people")
    with pytest.raises(ValueError, match="same speed"):
        speed_family([exact_primitive(c, velocity=(0.4, 0.0))] * 2)
    fam = speed_family([exact_primitive(c, velocity=(s, 0.0)) for s in (0.4, 0.8)])
    with pytest.raises(ValueError, match=r"speed 0.9 lies outside .*\[0.4, 0.8\]"):
        fam.check_speed(0.9)
    goal = exact_primitive(Rectangle(2.0, 2.0), kind="goal")
    with pytest.raises(ValueError, match="outside the speed family"):
        ElementSpec(fam, position=(0.0, 3.0), heading=0.0, velocity=(0.95, 0.0))
    with pytest.raises(ValueError, match="moves along its heading"):
        ElementSpec(fam, position=(0.0, 3.0), heading=0.0, velocity=(0.0, 0.6))
    spec = ElementSpec(fam, position=(0.0, 3.0), heading=math.pi, velocity=(-0.6, 0.0))
    assert abs(spec.speed - 0.6) < 1e-9
    make_composer([ElementSpec(goal, position=(0.0, 10.0), role="goal"), spec])


def test_with_motion_equals_a_composer_built_with_those_motions():
    """Turning a composer to new headings and speeds inside jit gives the step of a composer built
    from scratch with them (speed family and a static primitive in one scene)."""
    goal = exact_primitive(Rectangle(2.0, 2.0), kind="goal")
    fam = speed_family([exact_primitive(Circle(0.3), velocity=(s, 0.0)) for s in (0.4, 0.6, 0.8)])
    box = exact_primitive(Rectangle(0.8, 0.4))

    def build(h, v):
        return make_composer([ElementSpec(goal, position=(0.0, 10.0), role="goal"),
                              ElementSpec(fam, position=(0.5, 2.0), heading=h[0], velocity=v[0]),
                              ElementSpec(box, position=(-0.5, 1.5), heading=h[1], velocity=v[1])], V_min=0.3)

    h0, v0 = [0.0, 0.0], [(0.4, 0.0), (0.0, 0.0)]
    h1 = [2.1, -0.7]
    v1 = [(0.7 * math.cos(2.1), 0.7 * math.sin(2.1)), (0.0, 0.0)]
    a, b = build(h0, v0), build(h1, v1)
    turned = jax.jit(lambda c, h, v: c.with_motion(h, v))(a, jnp.asarray(h1), jnp.asarray(v1))
    pos = jnp.asarray([[0.5, 2.0], [-0.5, 1.5]], jnp.float32)
    step = jax.jit(compose_step)
    for agent in ([0.0, 0.0], [0.3, 1.2], [-1.0, 1.0]):
        ua, ia = step(turned, jnp.asarray(agent), pos)
        ub, ib = step(b, jnp.asarray(agent), pos)
        assert np.allclose(ua, ub, atol=1e-6) and np.allclose(ia.V, ib.V, atol=1e-6)
        assert np.allclose(ia.G, ib.G, atol=1e-6)
    assert not np.allclose(step(a, jnp.asarray([0.3, 1.2]), pos)[1].V, step(b, jnp.asarray([0.3, 1.2]), pos)[1].V)


# ----------------------------------------------------------------------------- closed loops
def _exact_composer(scene, cfg, **kw):
    goal = exact_primitive(scene.goal_shape, kind="goal")
    per = [exact_family(s, cfg.speed_range) if m else exact_primitive(s) for s, m in zip(scene.shapes, scene.moving)]
    return make_composer(field_element_specs(scene, goal, per, S.initial_world(scene, jax.random.PRNGKey(0))), **kw)


@pytest.mark.parametrize("cfg", [S.Doorway(horizon=250), S.Clutter(horizon=250)], ids=["doorway", "clutter"])
def test_exact_primitives_cross_static_and_oncoming_scenes(cfg):
    scene = S.field_scene(cfg)
    comp = _exact_composer(scene, cfg, V_min=0.3)
    ep = S.rollout_batch(scene, comp, jax.random.split(jax.random.PRNGKey(1), 12))
    m = S.episode_metrics(ep, np.asarray(comp.c), float(scene.dt))
    assert m["collision_rate"] == 0.0 and m["success_rate"] >= 0.9, m
    assert m["min_clearance"] > 0.0
    # the rollout drew each seed's world: element positions at t = 0 are that seed's layout
    w = S.initial_world(scene, jax.random.split(jax.random.PRNGKey(1), 12)[5])
    assert np.allclose(np.asarray(ep.cars[5, 0]), np.asarray(w.positions))


def test_hjb_compose_runs_the_crowd_and_refuses_keys_it_does_not_read(tmp_path):
    from hjb_jax.config.compose import ComposeConfig, validate_compose
    from hjb_jax.runs.compose import run_compose

    cfg = ComposeConfig(scenario=S.Crowd(n_people=3, horizon=120), controller="exact", episodes=4,
                        out_dir=str(tmp_path), gif=False, timing_calls=5, clearance=0.3)
    m = run_compose(cfg)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["scenario"] == "crowd" and saved["n_obstacles"] == 3 and saved["episodes"] == 4
    assert (tmp_path / "snapshot_000.png").is_file()
    assert m["collision_rate"] == 0.0
    with pytest.raises(ConfigError, match="reads goal=, people= and not obstacle="):
        validate_compose(ComposeConfig(scenario=S.Crowd(), obstacle="car"))
    with pytest.raises(ConfigError, match="oracle knows the street"):
        validate_compose(ComposeConfig(scenario=S.Doorway(), controller="oracle"))
    with pytest.raises(ConfigError, match="needs people="):
        validate_compose(ComposeConfig(scenario=S.Crowd(), goal="g"))
    with pytest.raises(ConfigError, match="one primitive per shape"):
        validate_compose(ComposeConfig(scenario=S.Clutter(), goal="g", obstacles=["a"]))


def test_scenario_kind_picks_the_dataclass_and_refuses_unknown_keys():
    from hjb_jax.config.compose import scenario_from_dict

    assert isinstance(scenario_from_dict({"kind": "doorway", "door_width": 2.0}), S.Doorway)
    assert isinstance(scenario_from_dict({"lane_y": [3.0]}), S.StreetCrossing)
    with pytest.raises(ConfigError, match=r"unknown config key 'scenario\.lane_y'"):
        scenario_from_dict({"kind": "crowd", "lane_y": [3.0]})
    with pytest.raises(ConfigError, match=r"scenario\.kind must be one of street, crowd, clutter, doorway"):
        scenario_from_dict({"kind": "maze"})


def test_noise_zero_is_the_noiseless_loop_and_noise_perturbs_what_it_names():
    cfg = S.Doorway(horizon=40)
    scene = S.field_scene(cfg)
    comp = _exact_composer(scene, cfg, V_min=0.3)
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    base = S.rollout_batch(scene, comp, keys)
    # Noise() (all zero) lowers to the very program of no noise, so its episodes are those of the
    # noiseless loop for any key (stronger than comparing the episodes of these three keys, and it
    # skips compiling the same program twice: measured back to back on one core, 93 s -> 73 s)
    def program(*noise):
        return S.rollout_batch.lower(scene, comp, keys, *noise).as_text()

    assert program(S.Noise()) == program()
    for kw in ({"position": 0.05}, {"velocity": 0.1}, {"actuation": 0.1}):
        ep = S.rollout_batch(scene, comp, keys, S.Noise(**kw))
        # the world is the same draw; the agent's path differs
        assert np.array_equal(np.asarray(ep.cars), np.asarray(base.cars)), kw
        assert not np.allclose(np.asarray(ep.agent), np.asarray(base.agent)), kw
    # actuation noise (the last episode batch) moves the agent off the input it reports
    step = np.diff(np.asarray(ep.agent), axis=1)[:, :10]
    assert not np.allclose(step, float(scene.dt) * np.asarray(ep.u)[:, :10], atol=1e-4)
    step = np.diff(np.asarray(base.agent), axis=1)[:, :10]
    assert np.allclose(step, float(scene.dt) * np.asarray(base.u)[:, :10], atol=1e-5)


@pytest.mark.slow
def test_learned_speed_family_against_eq9_at_three_speeds(tmp_path):
    """Two default B-spline primitives of the person disc (r 0.3) at 0.4 and 0.8, as one family,
    against Eq. (9) at 0.4, 0.6 (between: the interpolation rule) and 0.8 on the disc of radius 5
    outside the element. Measured (2-core CPU, 2026-12-17) with the six members 0.4..0.9 of
    docs/composition.md: V rel. RMSE 0.006 to 0.0095, cosine >= 0.9993 at every speed; bar here
    0.03 / 0.99 (the 0.4 spacing adds about 0.3% of interpolation error, measured on exact members)."""
    from hjb_jax import load_primitive
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    members = []
    for s in (0.4, 0.8):
        cfg, d = train_config(["element=circle", "element.radius=0.3", f"element.velocity=[{s},0.0]", "discount=0",
                               "progress=false", "trainer.posterior.enabled=false", "figures=false"])
        run(cfg, tmp_path / f"p{s}", resolved=d)
        members.append(load_primitive(tmp_path / f"p{s}"))
    fam = speed_family(members)
    c = Circle(0.3)
    rng = np.random.default_rng(0)
    r, a = 5.0 * np.sqrt(rng.uniform(0.01, 1.0, 6000)), rng.uniform(-np.pi, np.pi, 6000)
    x = np.c_[r * np.cos(a), r * np.sin(a)]
    x = jnp.asarray(x[np.linalg.norm(x, axis=1) > 0.3], jnp.float32)
    for s in (0.4, 0.6, 0.8):
        V, U = fam.value_policy(x, jnp.full(x.shape[0], s, jnp.float32))
        Ve, Ue = ref.exact_moving(c, jnp.asarray([s, 0.0], jnp.float32), 0.5, x)
        rel = float(jnp.sqrt(jnp.mean((V - Ve) ** 2) / jnp.mean(Ve ** 2)))
        cos = np.sum(np.asarray(U) * np.asarray(Ue), 1) / np.maximum(
            np.linalg.norm(U, axis=1) * np.linalg.norm(Ue, axis=1), 1e-12)
        assert rel <= 0.03 and cos.mean() >= 0.99, (s, rel, cos.mean())


def _saved(path, shape, velocity=(0.0, 0.0), kind="obstacle"):
    """A small GP primitive of ``shape`` written to ``path`` (its numbers do not matter here)."""
    from hjb_jax.element.cost import Cost
    from hjb_jax.models.gp import GPModel, disc_base_points
    from hjb_jax.primitive.core import Primitive, save_primitive

    m = GPModel(disc_base_points(3.0, 1.0), 0.75)
    m = m.with_heads(critic_head=jnp.ones(m.n_base), actor_head=jnp.zeros((m.n_base, 2)))
    save_primitive(path, Primitive(model=m, shape=shape, velocity=jnp.asarray(velocity, jnp.float32), cost=Cost(0.5),
                                   discount=jnp.float32(0.0), domain_radius=jnp.float32(5.5),
                                   u_max=jnp.float32(1.0), kind=kind))
    return str(path)


def test_a_primitive_of_another_shape_is_refused_naming_both(tmp_path):
    """The street and the field scenes check each learned primitive's shape against the scene's."""
    from hjb_jax.config.compose import ComposeConfig
    from hjb_jax.runs.compose import build_controller, build_scene

    goal1 = _saved(tmp_path / "goal1", Rectangle(1.0, 1.0), kind="goal")
    goal2 = _saved(tmp_path / "goal2", Rectangle(2.0, 2.0), kind="goal")
    car = _saved(tmp_path / "car", Rectangle(4.0, 2.0), velocity=(0.8, 0.0))
    cfg = ComposeConfig(goal=goal1, obstacle=car)
    with pytest.raises(ConfigError, match=r"goal: .*width=1\.0.*goal square is .*width=2\.0.*scenario\.goal_size"):
        build_controller(cfg, build_scene(cfg))
    cfg = ComposeConfig(goal=goal2, obstacle=car, scenario=S.StreetCrossing(car_size=[3.0, 1.5]))
    with pytest.raises(ConfigError, match=r"obstacle: .*width=4\.0.*car is .*width=3\.0.*scenario\.car_size"):
        build_controller(cfg, build_scene(cfg))
    wall = _saved(tmp_path / "wall", Rectangle(3.0, 0.4))
    person = _saved(tmp_path / "person", Circle(0.3), velocity=(0.6, 0.0))
    cfg = ComposeConfig(scenario=S.Doorway(speed_range=[0.6, 0.6]), goal=goal2, wall=wall, people=[person])
    with pytest.raises(ConfigError, match=r"wall: .*width=3\.0.*wall is .*width=4\.0"):
        build_controller(cfg, build_scene(cfg))
    cfg.wall = _saved(tmp_path / "wall4", Rectangle(4.0, 0.4))
    assert build_controller(cfg, build_scene(cfg)) is not None
    cfg.scenario = S.Doorway(speed_range=[0.5, 0.7])
    with pytest.raises(ConfigError, match=r"scenario\.speed_range\[0\]: speed 0\.5 lies outside .*\[0\.6, 0\.6\]"):
        build_controller(cfg, build_scene(cfg))
