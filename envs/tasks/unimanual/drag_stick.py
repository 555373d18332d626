"""`drag_stick`: "use the stick to drag the cube onto the {colour} target" (RLBench
reach_and_drag). Unimanual.

Scene: on the far side of the table (seen from the acting arm) a cube (`cube`, free, `object`, NOT
graspable: it can only be moved with the stick); near the arm a stick (`stick`, a capsule lying on the
table, free, graspable); between them a row of four square target areas of distinct colours (visual
plates on placement joints, see _arm_frame).

Placement: the cube jitters in x, y and yaw; the stick in x, y and yaw; the row's y and each target's x
jitter; which colour sits in which slot of the row is a random permutation per episode.

Variations (4): which colour: red, green, blue, yellow.

Success: the cube's centre lies within `success_half` of the named target's centre (in the target's
frame) and the cube rests on the table. The cube on another target, or not all the way, fails.

Expert (10 keyframes, and 4 more per re-placement; `num_expert_steps` 18; from the current poses,
like RLBench's waypoints):
  0. above the stick's grasp point (`grasp_offset` from its centre, on the end nearer the arm's
     right), gripper open, top-down, fingers across the stick (lifted path);
  1. straight down (TCP `grasp_depth` below the stick's axis) and close: weld;
  2. straight up by `hover`;
  3. at that height, over its place: across the line from the target through the cube, on the
     cube's far side (`gap` behind it); the hand's target follows from the stick's pose in the hand
     measured now, turned by the one of the two angles that leaves the wrist nearest its natural yaw
     (the turn happens clear of the cube; on the controller's lifted path the swinging stick knocked
     the cube away in 4 of 16 episodes);
  4. straight down to `clearance` above the table;
  5. up to the cube (`touch_gap`): struck at speed, the cube shot ahead;
  6 on. drag, re-aimed every keyframe: the stick turns (at most `max_turn`) across the current line
     from the cube to the target and moves at most `drag_step` along it (one long drag overshot by
     4-10 cm); hold still once the cube is within `settled` of the target's centre. Re-placement:
     once the cube is no longer ahead of the stick (its centre not in front of the stick's axis on
     the target's side, beyond an end, or the line more than `replace_turn` off the stick's normal:
     it overshot, slid off or tipped), the keyframe lifts the stick straight up by `hover` (as 2),
     the next ones take it over its new place (as 3; of the two turns, the one with the smaller
     wrist cost plus `reach_weight` times the hand's distance from the arm's base) and down (as 4,
     once the stick is within `place_tol` / `place_yaw_tol` of the place), and one with the stick
     more than `touch_trigger` behind the cube brings it up to the cube (as 5). All of it is decided
     from the current state (the stick's height tells a lifted stick), so it repeats while the
     budget lasts.

Measured (MJX on CPU, 2026-12-18): benchmarks/task_success, 32 seeds per variation: see
benchmarks/RESULTS.md. Found on its episodes (each fix measured on the failing seeds and two
others, 8/8 after it): grasped with the TCP at the stick's axis, the fingertips' edges wedged over the
capsule and a finger sank ~1 cm into it (now `grasp_depth` below the axis: at most 4.6 mm in 8
episodes, < 1 mm in 7); the move to the placement at a hover of 0.15 m knocked the cube over (4 of 128
episodes; the stick, 26 cm beyond the grasp at its far end, likely swung into it; now 0.22 m); a cube
tipped onto a side face was aimed at as if upright (its extent along the line now counts all three
axes).
At 87f5571 (expert 127/128, discretised 126/128) all three failures (found at 19bdc0c with the
task_success episode keys: discretised blue seeds 5 and 10, expert red seed 28) went the same way: the
cube came within 3.5-6 cm of the target, then (overshot past it, tipped over in one) moved away from it
over the next keyframes and stalled 8-9 cm off: the re-aimed drags, turning at most `max_turn`, pushed
it from the wrong side. Now re-placed (2026-12-18, MJX on CPU): those three succeed (13-14 keyframes);
without the reach term one new failure (discretised blue seed 14: the cube near the row's left end,
the hand on the stick's left end did not get down), with it 32/32 on a mixed set (those four, the
discretised expert on the other colours seeds 0-6, the expert on blue seeds 0-6). Then
`python -m benchmarks.task_success --tasks drag_stick --seeds 32 --batch-size 32 --compile-workers 1`:
expert 128/128, discretised expert 128/128 (32/32 on every colour), no-op 0%, random 0%; bars met
(2421 s, compile 63 s, beside two other MJX jobs).
Left arm acting (the same code, jit + scan over vmapped env.step, keyframes replayed in C MuJoCo,
demos.episode_keys seeds 0-7, the 4 colours twice): 8/8, IK position error at most 7 mm, deepest
overlap 0.8 mm (the stick in the fingers).
Before (2026-12-18, three seed sets, 20 per variation): 80/80 with this 190 g cube; with a 62 g cube
it tipped over ahead of the stick: 43/48; with that cube and `max_turn` 0.3, `drag_step` 0.12: 12/16;
a 7-keyframe expert with a lifted path for the placements and one re-placement: 9/16. Also measured
worse with the light cube: grasping the stick at its centre (it then does not sag ~6 deg in the
weld), pushing 1.5 cm above the table, thinner colliders with friction 0.5, one box on an invisible
plane at the table's height (6-9/16). A 10 mm stick (axis at the cube's mid-height): 26/32.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
COLOURS = ("red", "green", "blue", "yellow")


@base.register
class DragStick(base.Task):
  name = "drag_stick"
  kind = "unimanual"
  num_expert_steps = 18             # 10, and room for two re-placements (4 keyframes each)

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "cube_half": 0.025,
        "cube_density": 1500.0,        # 190 g (at 500, 62 g, it tipped over ahead of the stick)
        "cube_x": (0.14, 0.26),        # layout frame
        "cube_y": (0.12, 0.16),
        "cube_yaw": (-0.5, 0.5),
        "target_x": (0.02, 0.14, 0.26, 0.38),   # slots of the row
        "target_x_jitter": 0.01,
        "target_y": (-0.08, -0.04),
        "target_half": 0.045,
        "success_half": 0.035,
        "stick_radius": 0.012,
        "stick_half_length": 0.15,
        "stick_x": (0.16, 0.24),
        "stick_y": (-0.23, -0.19),
        "stick_yaw": (-0.3, 0.3),
        # expert
        "approach": 0.08,
        "grasp_offset": 0.11,          # grasp point from the stick's centre along it
        "grasp_depth": 0.006,          # TCP this far below the stick's axis when grasping (at the axis, the
                                       # fingertips' edges wedged over it and sank ~1 cm in)
        "clearance": 0.013,            # stick bottom above the table while dragging: its axis at the
                                       # cube's mid-height (lower, it wedged under the rounded colliders)
        "gap": 0.035,                  # stick surface behind the cube's back when placed
        "hover": 0.22,                 # stick this far above its dragging height while turned (at 0.15
                                       # the swinging stick knocked the cube in 4 of 128 episodes)
        "max_turn": 0.12,              # rad, the stick's turn per dragging keyframe
        "contact_range": 0.08,         # the cube kept this close to the stick's centre along it
        "touch_gap": 0.003,            # stick surface this far behind the cube after the approach
        "drag_step": 0.1,              # at most this far per dragging keyframe (slow: no overshoot)
        "settled": 0.012,
        # re-placing (dragging keyframes): the stick is lifted and placed behind the cube again (like
        # keyframes 2-5) once the cube is no longer ahead of it: on its far side from the target, off
        # its ends, or more than `replace_turn` off the line to the target
        "replace_turn": 0.35,          # rad
        "place_tol": 0.04,             # stick centre this close to its place (and turned within
        "place_yaw_tol": 0.2,          # this, rad) when lifted: go down
        "touch_trigger": 0.02,         # stick surface this far behind the cube: bring it up first
        "reach_weight": 5.0,           # rad per metre of the hand from the arm's base (re-placing)
    }

  def instructions(self):
    return tuple(f"use the stick to drag the cube onto the {c} target" for c in COLOURS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    h, th = c["cube_half"], c["target_half"]
    if not 0 < c["success_half"] <= th:
      raise ValueError(f"drag_stick: need 0 < success_half <= target_half, got {c['success_half']}, {th}")
    if not 0 < c["grasp_offset"] < c["stick_half_length"]:
      raise ValueError(f"drag_stick: need 0 < grasp_offset < stick_half_length, got "
                       f"{c['grasp_offset']}, {c['stick_half_length']}")
    targets = "".join(f"""
    <body name="target_{col}" pos="0 0 {T + 0.0005}">
      {_arm_frame.placement_joints(f"target_{col}", damping=10.0)}
      <geom name="target_{col}_geom" class="visual" type="box" size="{th:g} {th:g} 0.0005" mass="0.1"
            rgba="{base.NAMED_RGBA[col]}"/>
    </body>""" for col in COLOURS)
    # Drawn as a box; collides through four vertical capsules in its corners whose envelope is the
    # box (box-capsule contacts with the table stay calm when the cube is pushed; box-box ones in MJX
    # 3.17 launch a pushed box now and then).
    rc = h / 2
    cx = h - rc
    corners = "".join(
        f'<geom name="cube_collider{i}" class="object" type="capsule" fromto="{sx * cx:g} {sy * cx:g} '
        f'{-cx:g} {sx * cx:g} {sy * cx:g} {cx:g}" size="{rc:g}" rgba="1 1 1 0"/>'
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))))
    mass = c["cube_density"] * 8 * h ** 3
    r, sl = c["stick_radius"], c["stick_half_length"]
    body = f"""
    <body name="cube" pos="0.2 0.1 {T + h:g}">
      <freejoint/>
      <inertial pos="0 0 0" mass="{mass:g}" diaginertia="{mass * 2 * h * h / 3:g} {mass * 2 * h * h / 3:g} {mass * 2 * h * h / 3:g}"/>
      <geom name="cube_geom" class="visual" type="box" size="{h:g} {h:g} {h:g}" rgba="0.9 0.9 0.9 1"/>
      {corners}
    </body>
    <body name="stick" pos="0.2 -0.2 {T + r:g}">
      <freejoint/>
      <geom name="stick_geom" class="object" type="capsule" fromto="{-sl:g} 0 0 {sl:g} 0 0" size="{r:g}"
            density="400" rgba="0.55 0.35 0.18 1"/>
    </body>{targets}"""
    return scene_lib.TaskAssets(worldbody=body, graspable=("stick",))

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._cube = bound.body("cube")
    self._cube_qpos = bound.free_qpos("cube")
    self._stick = bound.body("stick")
    self._stick_qpos = bound.free_qpos("stick")
    self._target_placement = [_arm_frame.placement_qpos(bound, f"target_{c}") for c in COLOURS]
    self._target_geom = jnp.array([bound.geom(f"target_{c}_geom") for c in COLOURS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])
    self._base = jnp.asarray(bound.index.base_pos)[robot.ARMS.index(self.frame.arm), :2]

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 9)
    cube = jnp.array([base.uniform(k[0], *c["cube_x"]), base.uniform(k[1], *c["cube_y"])])
    qpos = qpos.at[self._cube_qpos:self._cube_qpos + 7].set(jnp.concatenate([
        f.xy(cube), jnp.array([T + c["cube_half"]]), base.yaw_quat(f.yaw(base.uniform(k[2], *c["cube_yaw"])))]))
    stick = jnp.array([base.uniform(k[3], *c["stick_x"]), base.uniform(k[4], *c["stick_y"])])
    qpos = qpos.at[self._stick_qpos:self._stick_qpos + 7].set(jnp.concatenate([
        f.xy(stick), jnp.array([T + c["stick_radius"]]),
        base.yaw_quat(f.yaw(base.uniform(k[5], *c["stick_yaw"])))]))
    slot = jax.random.permutation(k[6], len(COLOURS))
    row = base.uniform(k[7], *c["target_y"])
    jitter = base.uniform(k[8], -c["target_x_jitter"], c["target_x_jitter"], (len(COLOURS),))
    for i, adr in enumerate(self._target_placement):
      xy = jnp.stack([jnp.asarray(c["target_x"])[slot[i]] + jitter[i], row])
      qpos = _arm_frame.set_placement(qpos, adr, f.xy(xy), _arm_frame.wrap(f.yaw(0.0)))
    return qpos, {}

  def cube_on_target(self, data) -> jax.Array:
    """bool [4]: the cube's centre within `success_half` of each target's centre, resting."""
    c = self.config
    pos = data.xpos[self._cube]
    inside = _arm_frame.inside_areas(data, pos, self._target_geom, c["success_half"])
    resting = jnp.abs(pos[2] - (T + c["cube_half"])) < 0.01
    return inside & resting

  def success(self, data, info):
    return self.cube_on_target(data)[info["variation"]]

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    h, r = c["cube_half"], c["stick_radius"]
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    stick = data.xpos[self._stick]
    stick_x = data.xmat[self._stick].reshape(3, 3)[:, 0]
    stick_yaw = jnp.arctan2(stick_x[1], stick_x[0])
    # Grasp point: the end on the acting arm's right (layout +x).
    side = jnp.sign(jnp.dot(stick_x[:2], self.frame.vec(jnp.array([1.0, 0.0]))))
    side = jnp.where(side == 0, 1.0, side)
    grip_point = stick + side * c["grasp_offset"] * stick_x
    grasp_yaw = _arm_frame.closest_equivalent_yaw(stick_yaw, natural)
    down = base.top_down_quat(grasp_yaw)
    grasp = grip_point.at[2].set(T + r - c["grasp_depth"])
    above = grasp + jnp.array([0.0, 0.0, c["approach"]])

    # The drag line: from the cube through the target.
    cube = data.xpos[self._cube]
    cube_rot = data.xmat[self._cube].reshape(3, 3)
    goal = data.geom_xpos[self._target_geom[info["variation"]]][:2]
    to_goal = goal - cube[:2]
    dist = jnp.linalg.norm(to_goal)
    u = to_goal / jnp.maximum(dist, 1e-6)
    support = h * jnp.sum(jnp.abs(u @ cube_rot[:2]))       # the cube's extent along u (any pose)
    behind = support + r                       # stick axis behind the cube's centre when touching
    stick_z = T + r + c["clearance"]
    # Placing: the stick across the line; of the two turns that do it, the one leaving the hand's
    # yaw closest to the arm's natural one (the turn happens at `hover`, clear of the cube).
    across = jnp.arctan2(u[1], u[0]) + jnp.pi / 2
    delta = _arm_frame.wrap(across - stick_yaw)
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    hand_yaw = _arm_frame.yaw_of(tcp_rot)
    alt = _arm_frame.wrap(delta + jnp.pi)
    start = jnp.concatenate([cube[:2] - (behind + c["gap"]) * u, jnp.array([stick_z])])
    cost = lambda d: jnp.abs(_arm_frame.wrap(hand_yaw + d - natural))
    # (re-placing, k >= 6: also the hand's distance from the arm's base, `reach_weight` rad per metre:
    # with the cube near the row's left end, the hand on the stick's left end did not get down)
    hand_at = lambda d: start[:2] + (_arm_frame.rotz(d) @ (tcp - stick))[:2]
    reach = lambda d: jnp.where(k >= 6, c["reach_weight"] * jnp.linalg.norm(hand_at(d) - self._base), 0.0)
    delta = jnp.where(cost(alt) + reach(alt) < cost(delta) + reach(delta), alt, delta)
    rot = _arm_frame.rotz(delta)
    place_pos = start + rot @ (tcp - stick)
    place_quat = robot.mat_to_quat(rot @ tcp_rot)
    lift = jnp.array([0.0, 0.0, c["hover"]])
    # Dragging, re-aimed at every keyframe from where the cube is now: the stick turns (by at most
    # `max_turn`) to lie across the line from the cube to the target again, about the point where the
    # cube touches it, and that point moves up to `drag_step` along the line.
    turn = _arm_frame.wrap(across - stick_yaw)
    turn = jnp.where(jnp.abs(turn) > jnp.pi / 2, _arm_frame.wrap(turn + jnp.pi), turn)
    drag_rot = _arm_frame.rotz(jnp.clip(turn, -c["max_turn"], c["max_turn"]))
    along = jnp.clip(jnp.dot(cube[:2] - stick[:2], stick_x[:2]), -c["contact_range"], c["contact_range"])
    # Where the cube is seen from the stick: `push` is the stick's normal on the target's side.
    stick_dir = stick_x[:2] / jnp.maximum(jnp.linalg.norm(stick_x[:2]), 1e-6)
    push = jnp.array([-stick_dir[1], stick_dir[0]])
    push = jnp.where(jnp.dot(push, u) < 0, -push, push)
    rel = cube[:2] - stick[:2]
    ahead = jnp.dot(rel, push)                 # the cube's centre in front of the stick's axis
    lost = ((ahead < r) | (jnp.abs(turn) > c["replace_turn"])
            | (jnp.abs(jnp.dot(rel, stick_dir)) > c["stick_half_length"] - h))
    far = ahead - behind > c["touch_trigger"]
    lifted = stick[2] > stick_z + c["hover"] / 2
    over = ((jnp.linalg.norm(stick[:2] - start[:2]) < c["place_tol"])
            & (jnp.abs(_arm_frame.wrap(delta)) < c["place_yaw_tol"]))
    # (the first one only brings the stick up to the cube: struck at speed, the cube shot ahead)
    advance = jnp.where((k == 5) | far, -c["touch_gap"], jnp.minimum(dist, c["drag_step"]))
    contact = cube[:2] + (advance - behind) * u
    centre = jnp.concatenate([contact - along * (drag_rot @ stick_x)[:2], jnp.array([stick_z])])
    drag_pos = centre + drag_rot @ (tcp - stick)
    drag_quat = robot.mat_to_quat(drag_rot @ tcp_rot)
    tcp_quat = robot.mat_to_quat(tcp_rot)

    up = tcp + jnp.array([0.0, 0.0, stick_z + c["hover"] - stick[2]])

    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    # Dragging keyframes (6 on): re-place when lost (lift; over the place; down; then, the stick
    # `gap` behind the cube, `far` brings it up to the cube), else drag.
    drag = kk >= 6
    replace_up = drag & ~lifted & lost
    replace_over = drag & lifted & ~over
    replace_down = drag & lifted & over
    pos = jnp.select([kk == 0, kk == 1, (kk == 2) | replace_up, (kk == 3) | replace_over,
                      (kk == 4) | replace_down],
                     [above, grasp, up, place_pos + lift, place_pos], drag_pos)
    quat = jnp.select([kk <= 1, (kk == 2) | replace_up, (kk <= 4) | replace_over | replace_down],
                      [down, tcp_quat, place_quat], drag_quat)
    grip = jnp.where(kk == 0, 1.0, 0.0)
    ignore = jnp.where(kk == 0, 0.0, 1.0)
    hold = (kk >= 5) & (dist < c["settled"])
    pos = jnp.where(hold, tcp, pos)
    return _arm_frame.arm_action(pos, quat, grip, ignore)
