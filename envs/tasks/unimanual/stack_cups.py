"""`stack_cups`: "stack the other cups on top of the {colour} cup" (RLBench stack_cups). Unimanual.

Colours per episode, as in RLBench's 20-colour tasks (_colours): one cup is drawn in the variation's
colour, the other two in random other ones.

Scene: three cups (free, graspable `object`s) standing upright on the near half of the table. A cup
is a square, open-topped body of five boxes (MJX 3.17 has no box-cylinder collider): four vertical
walls (2 `half_width` wide outside, 2 `wall_half` thick) up to the rim at `height`, and a heavy
floor plate (2 `floor_half` thick, a low centre of mass) whose edges lie under the middle of the
walls; its origin is the centre of its bottom. Cups stack
rim on floor: a cup set onto another rests with its floor plate on the lower cup's four wall tops,
`height` above it (flat face contacts). Nesting (walls tilted outwards, a cup sliding into the one
below until the tapered faces touch) was tried first and dropped: in MJX 3.17 (the scene's 3 solver
iterations; not retried with 8) a cup let fall 15 mm onto its nested pose, 1 mm and 0.02 rad off,
wedged between the thin tilted walls and was thrown off the table (aligned, from 2-6 mm, it nested).
The fingers grasp a wall: the inner finger, open, clears the far wall by 11 mm. The scene runs 8
Newton iterations (`scene_defaults`): with 3, released cups bounced on the stack and a stack of three
threw cups off the table while the hand rose past it.

Placement: three slots in a row along the layout frame's x (`slot_x`), at a random row y; which cup
stands in which slot is random; each cup jitters by +- `jitter` in x and y (so they stay >= 0.12 m
apart) and gets a random yaw.

Variations (20): the named cup's colour, COLOURS[v]; the other two take random other colours.

Success: the named cup stands upright on the table (its bottom within `table_tol` of the table top),
and each other cup is upright (its axis within acos(`upright_cos`) of the vertical), its axis within
`centre_tol` of the named cup's axis in xy, its bottom at least `min_rise` above the named cup's
(standing on it or on a cup standing on it), and no gripper holds a cup.

Expert (6 keyframes per other cup, in index order; 12; from the current poses like RLBench's
waypoints):
  6i.   above one of the cup's walls (`approach`), gripper open, top-down with the fingers across that
        wall: of the two pairs of walls, the one whose wrist yaw is nearest the natural one (period
        pi/2, as close_jar), of that pair the wall facing away from the stack (the hand's long side
        reaches 9.5 cm either way along the fingers); lifted path;
  6i+1. straight down, the TCP `grasp_depth` below the rim inside the wall (the fingers straddle it),
        and close: weld;
  6i+2. carry it (lifted path) to `hover` above its release pose on the current top of the stack, its
        axis over the named cup's axis, turned about the vertical to the top cup's yaw (of the four
        turns that do it, the one leaving the wrist nearest its natural yaw); the hand's target
        follows from where the cup sits in the hand now (target = cup target + turn @ (tcp - cup));
  6i+3. straight down (re-aimed from the pose now): its bottom `drop` above the top cup's rim;
  6i+4. open: released, it drops onto the rim;
  6i+5. the hand straight up by `approach`.
For an instruction whose colour no cup has (the expert of another episode's instruction), it holds
still.

Measured (MJX on CPU, 2026-12-18, jit + scan over vmap'd env.step, 13 keyframes): right arm acting,
40 episodes covering all 20 variations (seeds 0-4, 8 variations each), left arm 16 (seeds 0-1):
success in 56/56, each from keyframe 11 (the second release) on and still at keyframe 13; the
stacked cups' axes within 1.0 mm of the named cup's, each 75.0 mm (+- 0.02) above the one below;
the named cup moved < 0.15 mm; deepest overlap of two geoms in any keyframe 0.23 mm (a finger on a
held wall). The expert of an instruction no cup's colour matches (8 episodes): held still, no cup
moved. benchmarks/task_success has not been run on it yet.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame
from envs.tasks.unimanual import _colours

T = scene_lib.TABLE_HEIGHT
COLOURS = _colours.COLOURS
CUPS = ("cup_a", "cup_b", "cup_c")
PARTS = ("floor", "wall_px", "wall_nx", "wall_py", "wall_ny")   # each cup's geoms, in this order
STEPS_PER_CUP = 6


def cup_geoms(cup: str, config, rgba: str) -> list[str]:
  """MJCF geoms of a square, open-topped cup of boxes named `cup` (PARTS; origin at the centre of its
  bottom): a floor plate and four walls from its top to the rim, of config "half_width", "height",
  "wall_half", "floor_half", "floor_density", "wall_density". Shared with place_cups' mugs."""
  w, h, t, f = config["half_width"], config["height"], config["wall_half"], config["floor_half"]
  hw, zc = 0.5 * h - f, 0.5 * h + f          # walls: from the floor plate's top to the rim
  walls = {"wall_px": (f"{w - t:g} 0", f"{t:g} {w:g} {hw:g}"),
           "wall_nx": (f"{t - w:g} 0", f"{t:g} {w:g} {hw:g}"),
           "wall_py": (f"0 {w - t:g}", f"{w:g} {t:g} {hw:g}"),
           "wall_ny": (f"0 {t - w:g}", f"{w:g} {t:g} {hw:g}")}
  # The floor plate's edges lie under the middle of the walls (not flush with their faces).
  geoms = [f'<geom name="{cup}_floor" class="object" type="box" pos="0 0 {f:g}" size="{w - t:g} {w - t:g} {f:g}" '
           f'density="{config["floor_density"]:g}" rgba="{rgba}"/>']
  for part, (xy, size) in walls.items():
    geoms.append(f'<geom name="{cup}_{part}" class="object" type="box" pos="{xy} {zc:g}" size="{size}" '
                 f'density="{config["wall_density"]:g}" rgba="{rgba}"/>')
  return geoms


@base.register
class StackCups(base.Task):
  name = "stack_cups"
  kind = "unimanual"
  num_expert_steps = 2 * STEPS_PER_CUP
  # With the scene's 3 Newton iterations, a stack of cups (many box-box contacts) bounced and threw
  # cups off the table at a release or while the hand rose past it (|qvel| spikes of 100-330).
  scene_defaults = {"solver_iterations": 8}

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "half_width": 0.038,           # outer half width
        "height": 0.075,
        "wall_half": 0.003,            # half thickness of a wall
        "floor_half": 0.003,           # half thickness of the floor plate
        "floor_density": 1500.0,       # a heavy floor keeps the cup's centre of mass low
        "wall_density": 400.0,
        "slot_x": (0.05, 0.2, 0.35),   # layout frame: the three slots of the row
        "row_y": (-0.19, -0.12),
        "jitter": 0.015,
        "centre_tol": 0.015,
        "min_rise": 0.005,
        "table_tol": 0.005,
        "upright_cos": 0.95,
        # expert
        "approach": 0.08,
        "grasp_depth": 0.012,          # TCP below the rim
        "hover": 0.04,                 # above the release pose
        "drop": 0.003,                 # the released cup's bottom above the rim
    }

  def instructions(self):
    return tuple(f"stack the other cups on top of the {c} cup" for c in COLOURS)

  # ---------------------------------------------------------------------------------------------
  @property
  def rise(self) -> float:
    """How far a cup standing on another's rim is above it (its bottom on the lower cup's rim)."""
    return self.config["height"]

  def assets(self):
    c = self.config
    w, t = c["half_width"], c["wall_half"]
    # The inner finger (open: 4 cm from the TCP, 1.6 cm thick) must clear the far wall's inner face.
    if not 2 * w - 3 * t > robot.FINGER_MAX + 0.016 + 0.003:
      raise ValueError(f"stack_cups: half_width {w} leaves the open inner finger no room in the cup")
    cups = []
    for i, cup in enumerate(CUPS):
      cups.append(f"""
    <body name="{cup}" pos="{0.05 + 0.15 * i:g} -0.15 {T}">
      <freejoint/>
      {"".join(cup_geoms(cup, c, "0.8 0.8 0.8 1"))}
    </body>""")
    return scene_lib.TaskAssets(worldbody="".join(cups), graspable=CUPS)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._cup = jnp.array([bound.body(cup) for cup in CUPS])
    self._cup_qpos = [bound.free_qpos(cup) for cup in CUPS]
    self._cup_slot = jnp.array([bound.slot(cup) for cup in CUPS])
    self.coloured_geoms = jnp.array([bound.geom(f"{cup}_{part}") for cup in CUPS for part in PARTS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 5)
    colour = _colours.named_and_other(k[0], variation, count=len(CUPS))
    slots = jnp.asarray(c["slot_x"])[jax.random.permutation(k[1], len(CUPS))]
    row = base.uniform(k[2], *c["row_y"])
    jitter = base.uniform(k[3], -c["jitter"], c["jitter"], (len(CUPS), 2))
    yaw = base.uniform(k[4], -jnp.pi / 4, jnp.pi / 4, (len(CUPS),))
    for i, adr in enumerate(self._cup_qpos):
      xy = f.xy(jnp.stack([slots[i], row]) + jitter[i])
      qpos = qpos.at[adr:adr + 7].set(jnp.concatenate([
          xy, jnp.array([T]), base.yaw_quat(_arm_frame.wrap(f.yaw(yaw[i])))]))
    rgba = jnp.repeat(jnp.asarray(_colours.RGBA)[colour], len(PARTS), axis=0)
    return qpos, {"colour": colour, "geom_rgba": rgba}

  def named_cup(self, info):
    """(index of the cup of the instruction's colour, whether there is one)."""
    return _colours.index_of_colour(info["task"]["colour"], info["variation"])

  @staticmethod
  def others(named):
    """Indices [2] of the two other cups, in index order."""
    return jnp.array([jnp.where(named == 0, 1, 0), jnp.where(named == 2, 1, 2)])

  def stacked_on(self, data, named) -> jax.Array:
    """bool [3]: each cup stands on cup `named` (on it, or on a cup standing on it): upright,
    its axis over the named cup's, its bottom above the named cup's."""
    c = self.config
    pos = data.xpos[self._cup]
    upright = data.xmat[self._cup].reshape(-1, 3, 3)[:, 2, 2] >= c["upright_cos"]
    centred = jnp.linalg.norm(pos[:, :2] - pos[named, :2], axis=-1) <= c["centre_tol"]
    above = pos[:, 2] - pos[named, 2] >= c["min_rise"]
    return upright & centred & above

  def success(self, data, info):
    c = self.config
    named, present = self.named_cup(info)
    pos = data.xpos[self._cup[named]]
    base_ok = (data.xmat[self._cup[named]].reshape(3, 3)[2, 2] >= c["upright_cos"]) & (
        jnp.abs(pos[2] - T) <= c["table_tol"])
    stacked = self.stacked_on(data, named)[self.others(named)]
    held = jnp.any(info["held"][:, None] == self._cup_slot[None])
    return present & base_ok & jnp.all(stacked) & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    named, present = self.named_cup(info)
    others = self.others(named)
    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    i, phase = kk // STEPS_PER_CUP, kk % STEPS_PER_CUP
    cup = others[i]
    top = jnp.where(i == 0, named, others[0])      # the current top of the stack
    pos = data.xpos[self._cup[cup]]
    rot = data.xmat[self._cup[cup]].reshape(3, 3)
    cup_yaw = _arm_frame.yaw_of(rot)
    top_pos = data.xpos[self._cup[top]]
    top_yaw = _arm_frame.yaw_of(data.xmat[self._cup[top]].reshape(3, 3))
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    tcp_quat = robot.mat_to_quat(tcp_rot)

    # Grasp: the fingers (the TCP's y, (sin yaw, -cos yaw)) along a wall's normal; of the two walls
    # on that axis, the one facing away from the stack.
    grasp_yaw = _arm_frame.closest_equivalent_yaw(cup_yaw + jnp.pi / 2, natural, jnp.pi / 2)
    normal = jnp.array([jnp.sin(grasp_yaw), -jnp.cos(grasp_yaw), 0.0])
    normal = jnp.where(jnp.dot(normal[:2], top_pos[:2] - pos[:2]) > 0, -normal, normal)
    local = rot.T @ normal * (c["half_width"] - c["wall_half"]) + jnp.array(
        [0.0, 0.0, c["height"] - c["grasp_depth"]])
    grasp = pos + rot @ local
    down = base.top_down_quat(grasp_yaw)

    # Place: on the top cup's rim, axis over the named cup's, yaw that of the top cup (mod pi/2),
    # by the turn that leaves the hand's yaw nearest the natural one. The held cup sags in the weld
    # (it hangs from one wall, a few degrees): the turn also tilts it back upright (the sag stays).
    turns = _arm_frame.wrap(top_yaw - cup_yaw) + jnp.pi / 2 * jnp.arange(-2, 3)
    hand_yaw = _arm_frame.yaw_of(tcp_rot)
    turn = turns[jnp.argmin(jnp.abs(_arm_frame.wrap(hand_yaw + turns - natural)))]
    turned = _arm_frame.rotz(turn) @ _arm_frame.level(rot[:, 2])
    target = jnp.concatenate([data.xpos[self._cup[named], :2],
                              top_pos[2:] + self.rise + c["drop"]])
    place = target + turned @ (tcp - pos)
    place_quat = robot.mat_to_quat(turned @ tcp_rot)
    up = jnp.array([0.0, 0.0, c["approach"]])
    hover = jnp.array([0.0, 0.0, c["hover"]])

    pos_k = jnp.stack([grasp + up, grasp, place + hover, place, tcp, tcp + up])[phase]
    quat_k = jnp.stack([down, down, place_quat, place_quat, tcp_quat, tcp_quat])[phase]
    grip = jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 1.0])[phase]
    ignore = jnp.array([0.0, 1.0, 0.0, 1.0, 1.0, 1.0])[phase]
    pos_k, quat_k, grip = _arm_frame.hold_still_unless(present, pos_k, quat_k, grip, tcp, tcp_quat)
    return _arm_frame.arm_action(pos_k, quat_k, grip, ignore)
