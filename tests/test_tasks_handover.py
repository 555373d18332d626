"""press_buttons, handover_item, handover_easy: success conditions on hand-set states, variations, and
scripted-expert / no-op / random-keyframe episodes with physical plausibility checks.

Each task has one module-scoped env (render=False) and ONE jitted episode runner (`_Runner`) with a
fixed batch size: the policy is picked by a traced index (expert, no-op, random; the expert may be
pointed at another variation's instruction), the keyframe budget is traced too, and a while-loop stops
once every episode of the batch has succeeded. So each task compiles once (~30-70 s on 2 CPU cores) and
the runs are short. The fast tests run the no-op for 3 keyframes (it holds still: later keyframes
change nothing) and the random policy for RANDOM_STEPS. The 32-seed expert bar and whole-budget
episodes are measured by benchmarks/task_success.py.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import rollout
from envs import scene as scene_lib
from envs.tasks.bimanual import press_buttons
from test_tasks_unimanual import spread_variations

# MJX episodes: their run time outweighs the extra compile time of XLA's optimisations
# (tests/conftest.py).
pytestmark = pytest.mark.xla_optimized

TABLE = scene_lib.TABLE_HEIGHT
EXPERT, NOOP, RANDOM = 0, 1, 2
SEEDS_PER_VARIATION = {"press_buttons": 1, "handover_item": 1, "handover_easy": 2}   # fast tests
MAX_VARIATIONS = 3             # at most this many variations in a batch (spread over all of them)
RANDOM_STEPS = 6             # keyframes of the random-policy episodes
PENETRATION_TOL = 0.01         # deepest allowed overlap of any two geoms in a keyframe state (m)
# Random keyframes may drive a tilted hand into the table with the full arm servo force; the soft
# contacts then give up to ~13 mm (measured: 12.8 mm, a finger, press_buttons, 25 random keyframes).
RANDOM_PENETRATION_TOL = 0.02
# The arms are stiff position servos: driven into each other they press their soft contacts together by
# up to ~2 cm; passing through would take > 9 cm (two link radii).
ARM_OVERLAP_TOL = 0.03
SCENE_HALF = 2.0               # task bodies stay within |x|, |y| < this (the table is 0.45 x 0.62 half;
                               # a random keyframe may bat an item off the table, not across the room)


# -------------------------------------------------------------------------------------------------
# One jitted episode runner per task.

def _episodes(env, rng, variations, mode, num_steps, shift):
  """B episodes; returns final state, qpos after each keyframe [T, B, nq], steps run, success [B].

  Like rollout.rollout (episodes that succeeded stay frozen), but the policy is chosen by `mode`, the
  budget `num_steps` is a traced value, the loop ends when all episodes succeeded, and the physics
  state of every keyframe is kept for the plausibility checks. With `shift` != 0 the expert acts on
  the instruction of variation (v + shift) % num_variations instead of the episode's own.
  """
  batch = variations.shape[0]
  k_reset, k_policy = jax.random.split(rng)
  state = jax.vmap(env.reset)(jax.random.split(k_reset, batch), variations)

  def expert(env_, s, key):
    v = (s.info["variation"] + shift) % env_.num_variations
    return env_.task.expert_action(s.data, {**s.info, "variation": v}, s.info["step"])

  policies = [expert, rollout.noop_policy, rollout.random_policy]

  def policy(s, key):
    return jax.lax.switch(mode, [functools.partial(p, env) for p in policies], s, key)

  trace = jnp.zeros((env.episode_length, batch, state.data.qpos.shape[-1]))

  def cond(carry):
    t, state, _ = carry
    return (t < num_steps) & ~jnp.all(state.metrics["success"])

  def body(carry):
    t, state, trace = carry
    keys = jax.random.split(jax.random.fold_in(k_policy, t), batch)
    new = jax.vmap(env.step)(state, jax.vmap(policy)(state, keys))
    finished = state.metrics["success"]
    new = jax.tree.map(lambda a, b: jnp.where(finished.reshape(finished.shape + (1,) * (a.ndim - 1)),
                                              a, b), state, new)
    return t + 1, new, trace.at[t].set(new.data.qpos)

  t, state, trace = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), state, trace))
  return state, trace, t, state.metrics["success"]


@dataclasses.dataclass
class _Runner:
  """Episodes of one task on a fixed batch: up to MAX_VARIATIONS variations, `seeds` episodes each
  (one compile)."""
  env: envs.Env
  seeds: int

  def __post_init__(self):
    self._run = jax.jit(functools.partial(_episodes, self.env))
    self.cache = {}
    self.variations = np.repeat(spread_variations(self.env.num_variations, MAX_VARIATIONS), self.seeds)

  def __call__(self, mode, seed, num_steps=None, shift=0, variations=None):
    variations = jnp.asarray(self.variations if variations is None else variations, jnp.int32)
    num_steps = self.env.episode_length if num_steps is None else num_steps
    state, trace, t, success = self._run(jax.random.key(seed), variations, jnp.int32(mode),
                                         jnp.int32(num_steps), jnp.int32(shift))
    return state, np.asarray(trace[:int(t)]), np.asarray(success)


def _runner(name):
  return _Runner(envs.load(name, render=False), SEEDS_PER_VARIATION[name])


@pytest.fixture(scope="module")
def buttons():
  return _runner("press_buttons")


@pytest.fixture(scope="module")
def handover():
  return _runner("handover_item")


@pytest.fixture(scope="module")
def handover_easy():
  return _runner("handover_easy")


# -------------------------------------------------------------------------------------------------
# Physical plausibility of recorded keyframe states (CPU MuJoCo on the same model).

def _arm_geoms(m, arm):
  return [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith(f"{arm}_")
          and (m.geom_contype[g] or m.geom_conaffinity[g])]


def _collide(m, a, b):
  return bool((m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a]))


def _deepest(m, trace, pairs):
  """Smallest signed distance (m) over keyframe states and geom pairs, and the pair's names."""
  d = mujoco.MjData(m)
  fromto = np.zeros(6)
  closest, where = np.inf, None
  for q in trace.reshape(-1, m.nq):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    for a, b in pairs:
      dist = mujoco.mj_geomDistance(m, d, a, b, 0.3, fromto)
      if dist < closest:
        closest, where = dist, (m.geom(a).name, m.geom(b).name)
  return closest, where


def check_plausible(env, trace, final_qvel, tol=PENETRATION_TOL):
  """No NaN; task bodies stay in the scene; no two colliding geoms overlap by more than
  PENETRATION_TOL (contacts of every colliding pair but arm-arm, e.g. finger-item, item-table,
  hand-button, hand-table)."""
  assert np.isfinite(trace).all(), "NaN/inf in qpos"
  assert np.isfinite(final_qvel).all(), "NaN/inf in qvel"
  m = env.mj_model
  d = mujoco.MjData(m)
  arm_set, where = set(_arm_geoms(m, "right") + _arm_geoms(m, "left")), None
  task_bodies = [b for b in range(m.nbody) if m.body(b).name.startswith(("item", "button"))]
  worst_contact = 0.0
  for q in trace.reshape(-1, m.nq):
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    for c in d.contact[:d.ncon]:
      if not (c.geom1 in arm_set and c.geom2 in arm_set):   # arm-arm: check_arms_apart
        if c.dist < worst_contact:
          worst_contact, where = c.dist, (m.geom(c.geom1).name, m.geom(c.geom2).name)
    pos = d.xpos[task_bodies]
    assert (np.abs(pos[:, :2]) < SCENE_HALF).all() and (pos[:, 2] > -0.05).all() and (
        pos[:, 2] < 2.0).all(), f"a task body left the scene: {pos}"
  assert worst_contact > -tol, f"geoms overlap by {-worst_contact:.4f} m at {where}"
  speed = np.abs(final_qvel)
  assert speed.max() < 20.0, f"something moves at {speed.max():.1f} (m|rad)/s at the end"


def arm_table_overlap(env, trace):
  """Deepest overlap of the table with the arm geoms (all that collide have contacts with it:
  tests/test_env.py's collision-class test)."""
  m = env.mj_model
  table = m.geom("table").id
  return _deepest(m, trace, [(g, table) for g in _arm_geoms(m, "right") + _arm_geoms(m, "left")])


def check_arms_apart(env, trace, tol=PENETRATION_TOL):
  """The geoms by which the arms collide with each other (hand, wrist and forearm of each; the fingers
  only touch the table, furniture and objects, see robot.COLLISION_CLASSES) never overlap by more
  than ARM_OVERLAP_TOL, and no arm geom (links, hand, fingers) reaches more than `tol` into the table.
  Returns the smallest arm-arm signed distance found (m)."""
  m = env.mj_model
  pairs = [(a, b) for a in _arm_geoms(m, "right") for b in _arm_geoms(m, "left") if _collide(m, a, b)]
  assert len(pairs) >= 16, "hands, wrists and forearms of the two arms should collide"
  closest, where = _deepest(m, trace, pairs)
  assert closest > -ARM_OVERLAP_TOL, f"the arms overlap by {-closest:.4f} m at {where}"
  table, where = arm_table_overlap(env, trace)
  assert table > -tol, f"{where[0]} reaches {-table:.4f} m into the table"
  return closest


# -------------------------------------------------------------------------------------------------
# Static description.

def test_registered_with_instructions():
  for name in ("press_buttons", "handover_item", "handover_easy"):
    assert name in envs.ALL_BIMANUAL_TASKS
  b = envs.instructions("press_buttons")
  assert len(b) == 5 and len(set(b)) == 5
  assert b[0] == "push the red and green button"
  assert all(i.startswith("push the ") and i.endswith(" button") for i in b)
  h = envs.instructions("handover_item")
  assert h == tuple(f"hand over the {c} item" for c in ("red", "green", "blue", "yellow", "purple"))
  assert envs.instructions("handover_easy") == ("hand over the item",)


def _hand_set(env, qpos_edits=None):
  """mjx.Data of a state set by hand: home posture, objects where the model puts them + edits."""
  m = env.mj_model
  d = mujoco.MjData(m)
  d.qpos[env.index.arm_qpos_adr.ravel()] = np.tile(envs.robot.HOME_Q, 2)
  for adr, value in (qpos_edits or {}).items():
    d.qpos[adr:adr + np.size(value)] = value
  mujoco.mj_forward(m, d)
  return mjx.put_data(m, d)


# -------------------------------------------------------------------------------------------------
# press_buttons: success and latching on hand-set states.

def test_buttons_success_needs_exactly_the_named_pair(buttons):
  env = buttons.env
  task = env.task
  d = _hand_set(env)
  n = len(press_buttons.COLOURS)
  for v, pair in enumerate(press_buttons.PAIRS):
    def ok(pressed):
      info = {"task": {"pressed": jnp.asarray(pressed)}, "variation": jnp.int32(v),
              "held": -jnp.ones(2, jnp.int32)}
      return bool(task.success(d, info))
    named = np.zeros(n, bool)
    named[list(pair)] = True
    assert ok(named), f"variation {v}: named pair pressed must succeed"
    assert not ok(np.zeros(n, bool)), "nothing pressed"
    assert not ok(np.ones(n, bool)), "pressing every button must not count"
    for one in pair:
      only = np.zeros(n, bool)
      only[one] = True
      assert not ok(only), f"variation {v}: one button of the pair is not enough"
    for wrong in set(range(n)) - set(pair):
      extra = named.copy()
      extra[wrong] = True
      assert not ok(extra), f"variation {v}: a wrong extra press fails the episode"
    for other in itertools.combinations(range(n), 2):
      if other != pair:
        wrong_pair = np.zeros(n, bool)
        wrong_pair[list(other)] = True
        assert not ok(wrong_pair), f"variation {v}: pair {other} is the wrong pair"


def test_buttons_press_is_read_from_the_cap_and_latched(buttons):
  env = buttons.env
  task = env.task
  adr = np.asarray(task._press_adr)
  pushed = _hand_set(env, {int(adr[0]): -0.015, int(adr[2]): -0.005})   # red down, blue half-way
  np.testing.assert_array_equal(task.pressed_now(pushed), [True, False, False, False])
  info = {"task": {"pressed": jnp.zeros(4, bool)}, "variation": jnp.int32(0)}
  latched = task.update(pushed, info)["pressed"]
  np.testing.assert_array_equal(latched, [True, False, False, False])
  # The cap pops back up: the press stays latched.
  rest = _hand_set(env)
  np.testing.assert_array_equal(task.pressed_now(rest), [False] * 4)
  np.testing.assert_array_equal(task.update(rest, {**info, "task": {"pressed": latched}})["pressed"],
                                [True, False, False, False])


def test_buttons_placement_is_random_and_separate(buttons):
  env = buttons.env
  task = env.task
  xys, orders = [], set()
  qpos0 = jnp.asarray(env.mj_model.qpos0)
  for seed in range(8):
    qpos, tstate = task.initialize(jax.random.key(seed), qpos0, jnp.int32(0))
    np.testing.assert_array_equal(tstate["pressed"], False)
    xy = np.array([[qpos[ax], qpos[ay]] for ax, ay in task._xy_adr])
    gaps = [np.abs(xy[i] - xy[j]).max() for i, j in itertools.combinations(range(4), 2)]
    assert min(gaps) > 2 * press_buttons._HOUSING_HALF[0], "buttons overlap"
    xys.append(xy)
    orders.add(tuple(np.argsort(xy[:, 1])))
  assert len(orders) > 3, "the colour order along the table should change between episodes"
  assert np.ptp(np.stack(xys)[:, :, 0]) > 0.1


# -------------------------------------------------------------------------------------------------
# handover: success on hand-set states.

def _handover_state(env, slot, z, y=0.0):
  task = env.task
  adr = task._qpos_adr[slot]
  return _hand_set(env, {adr: [0.25, y, z, np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]})


@pytest.mark.parametrize("fixture", ["handover", "handover_easy"])
def test_handover_success_needs_receiver_only_above_height(fixture, request):
  env = request.getfixturevalue(fixture).env
  task = env.task
  n = len(task.item_names())
  high = TABLE + task.config["min_height"] + 0.05
  low = TABLE + task.config["min_height"] - 0.05
  for v in range(env.num_variations):
    slot = int(task.target_slot(v))

    def ok(d, held):
      info = {"held": jnp.asarray(held, jnp.int32), "variation": jnp.int32(v), "task": {}}
      return bool(task.success(d, info))

    up, down = _handover_state(env, slot, high), _handover_state(env, slot, low)
    assert ok(up, [-1, slot]), "held by the receiving (left) gripper only, high: success"
    assert not ok(up, [slot, -1]), "held by the giver (right) only"
    assert not ok(up, [slot, slot]), "held by both grippers"
    assert not ok(up, [-1, -1]), "held by nobody (e.g. resting on something high)"
    assert not ok(down, [-1, slot]), "held by the receiver but below the height"
    for other in range(n):
      if other != slot:
        assert not ok(up, [-1, other]), f"variation {v}: the {task.colours[other]} item is wrong"
        # The giver holding a different item does not matter.
        assert ok(up, [other, slot])


def test_handover_placement_is_random_and_on_the_givers_side(handover):
  env = handover.env
  task = env.task
  centres, orders = [], set()
  for seed in range(8):
    xy, yaw = task.place(jax.random.key(seed))
    xy, yaw = np.asarray(xy), np.asarray(yaw)
    assert (xy[:, 1] < -0.1).all(), "items start on the right (giving) arm's side"
    assert np.abs(yaw - np.pi / 2).max() <= task.config["yaw_jitter"] + 1e-6
    gaps = [abs(xy[i, 0] - xy[j, 0]) for i, j in itertools.combinations(range(5), 2)]
    assert min(gaps) > 0.08, "items overlap"
    centres.append(xy)
    orders.add(tuple(np.argsort(xy[:, 0])))
  assert len(orders) > 3, "the colour order should change between episodes"


# -------------------------------------------------------------------------------------------------
# Episodes: expert, wrong-instruction expert, no-op, random.

def _expert_checks(runner):
  env = runner.env
  state, trace, success = runner(EXPERT, seed=0)
  print(f"\n{env.name}: expert {success.mean():.0%} of {success.size}, keyframes {trace.shape[0]}")
  assert success.mean() >= 0.95, f"expert succeeded on {success.mean():.0%}: {success}"
  assert trace.shape[0] <= env.task.num_expert_steps
  check_plausible(env, trace, np.asarray(state.data.qvel))
  check_arms_apart(env, trace)
  return state


def test_buttons_expert(buttons):
  state = _expert_checks(buttons)
  # The named buttons, and only they, are latched.
  named = jax.vmap(buttons.env.task.named)(state.info["variation"])
  np.testing.assert_array_equal(state.info["task"]["pressed"], named)


def test_handover_expert(handover):
  state = _expert_checks(handover)
  slots = np.asarray(state.info["variation"])
  np.testing.assert_array_equal(state.info["held"][:, 1], slots)
  np.testing.assert_array_equal(state.info["held"][:, 0], -1)


def test_handover_easy_expert(handover_easy):
  state = _expert_checks(handover_easy)
  np.testing.assert_array_equal(state.info["held"], [[-1, 0]] * handover_easy.seeds)


@pytest.mark.parametrize("fixture", ["buttons", "handover"])
def test_expert_for_another_instruction_fails(fixture, request):
  """Pressing the wrong pair of buttons / handing over an item of the wrong colour fails."""
  runner = request.getfixturevalue(fixture)
  env = runner.env
  state, trace, success = runner(EXPERT, seed=1, num_steps=env.task.num_expert_steps, shift=1)
  assert not success.any(), f"{env.name}: the other instruction's expert succeeded: {success}"
  other = (np.asarray(state.info["variation"]) + 1) % env.num_variations
  if env.name == "press_buttons":
    # It did press its two buttons (the wrong ones for this episode).
    np.testing.assert_array_equal(state.info["task"]["pressed"], jax.vmap(env.task.named)(other))
  else:
    # It did hand over an item, of the wrong colour.
    np.testing.assert_array_equal(state.info["held"][:, 1], other)
    np.testing.assert_array_equal(state.info["held"][:, 0], -1)
  check_plausible(env, trace, np.asarray(state.data.qvel))


def _noop(runner, num_steps):
  state, trace, success = runner(NOOP, seed=2, num_steps=num_steps)
  assert trace.shape[0] == num_steps
  assert not success.any()
  check_plausible(runner.env, trace, np.asarray(state.data.qvel))
  # Holding still: the arms end where they started.
  arm = runner.env.index.arm_qpos_adr.ravel()
  home = np.broadcast_to(np.tile(envs.robot.HOME_Q, 2), trace[-1][:, arm].shape)
  np.testing.assert_allclose(trace[-1][:, arm], home, atol=0.02)


def _random_episodes(runner, num_steps, seed):
  """Random-keyframe episodes, cached on the runner (two tests look at the same run)."""
  key = ("random", num_steps, seed)
  if key not in runner.cache:
    runner.cache[key] = runner(RANDOM, seed=seed, num_steps=num_steps)
  return runner.cache[key]


def _random(runner, num_steps, seed=3):
  """Random keyframes: success < 5%; the episodes whose physics never diverged are physically
  plausible (divergence is tested separately, below)."""
  env = runner.env
  state, trace, success = _random_episodes(runner, num_steps, seed)
  # Episodes whose physics diverged (undone by env.step) are tested separately, below.
  sound = ~np.asarray(state.metrics["physics_diverged"])
  print(f"\n{env.name}: random {success.mean():.0%} of {success.size} in {num_steps} keyframes "
        f"({(~sound).sum()} episodes blew up)")
  assert success.mean() < 0.05
  assert sound.any()
  check_plausible(env, trace[:, sound], np.asarray(state.data.qvel)[sound], RANDOM_PENETRATION_TOL)
  closest = check_arms_apart(env, trace[:, sound], RANDOM_PENETRATION_TOL)
  print(f"closest approach of the arms {closest:.4f} m")
  return state


@pytest.mark.parametrize("fixture", ["buttons", "handover", "handover_easy"])
def test_random_keyframes_never_blow_up(fixture, request):
  """Random keyframes swing the arms at up to ~10 rad/s (the controller has no joint speed limit) and
  can make MJX diverge in handover episodes; env.step undoes such a keyframe and fails the episode
  (metrics["physics_diverged"]), so no state is ever non-finite."""
  runner = request.getfixturevalue(fixture)
  state, trace, success = _random_episodes(runner, RANDOM_STEPS, 3)
  bad = ~np.isfinite(trace).all(axis=(0, 2))
  assert not bad.any(), f"{bad.sum()} of {bad.size} random episodes reached NaN"
  assert np.isfinite(np.asarray(state.data.qvel)).all()
  diverged = np.asarray(state.metrics["physics_diverged"])
  print(f"\n{runner.env.name}: physics diverged in {diverged.sum()} of {diverged.size} episodes")
  assert not (diverged & success).any()


@pytest.mark.parametrize("fixture", ["buttons", "handover", "handover_easy"])
def test_noop_never_succeeds(fixture, request):
  _noop(request.getfixturevalue(fixture), num_steps=3)


@pytest.mark.parametrize("fixture", ["buttons", "handover", "handover_easy"])
def test_random_keyframes_fail_and_stay_physical(fixture, request):
  _random(request.getfixturevalue(fixture), num_steps=RANDOM_STEPS)


# The 32-seeds-per-variation expert bar and whole-budget no-op / random episodes are measured by
# benchmarks/task_success.py (figures in benchmarks/RESULTS.md), not here.
