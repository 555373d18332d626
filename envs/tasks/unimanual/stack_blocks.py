"""`stack_blocks`: "stack {2/3/4} {red/blue} blocks" (RLBench stack_blocks). Unimanual.

Scene: a square target area (a thin green visual plate on placement joints, see _arm_frame) and
`BLOCKS_PER_COLOUR` cubes of each colour in `COLOURS` (free, graspable `object`s). The blocks of the
colour that the instruction does not name are the distractors (as are the named blocks beyond the
count).

Placement: a grid of `grid_x` x `grid_y` slots in front of the acting arm (layout frame); the target
takes one random slot and the blocks random others; every block jitters by +- `jitter` in x and y and
gets a random yaw, the target a yaw jitter.

Variations (6): (count, colour) for count in 2, 3, 4 and colour in red, blue:
v = 2 * (count - 2) + colour index.

Success: exactly `count` blocks of the named colour stand in the target's column (their centres within
`success_half` of the target's centre, in its frame) and they fill the levels 0 .. count-1 of a stack on
the target (each centre within `level_tol` of T + (2 l + 1) `block_half`), and the gripper holds none of
them. Too few blocks, the wrong colour, blocks side by side, a block held over the stack or one block
too many all fail.

Expert (4 keyframes per block, 16 at most; closed loop from the current poses): for the l-th named
block (in index order):
  4l.   above it (`approach`), gripper open, top-down, fingers across one pair of its faces: of the two
        pairs, the one at the wrist yaw closest to the arm's natural one, except for a block within
        `stack_clearance` of a stack of two or more: then the one whose finger axis (the hand's long
        axis, +- 9.5 cm) points less towards the stack (the hand's underside, 4.5 cm above the TCP,
        would sweep the stack off the target); lifted joint path;
  4l+1. straight down (TCP at the block's centre) and close: weld;
  4l+2. carry it (lifted path) to `hover` above its release pose over the target's centre, turned so
        that its faces line up with the target's (by the multiple of 90 deg that brings the wrist
        nearest its natural yaw); the held block swings in the weld during a fast carry, and settles
        while the hand holds still;
  4l+3. re-aimed from where the block sits in the hand now: straight down to `drop` above its resting
        height at level l (centre over the target's centre, every level: errors do not add up along the
        stack) and open: it drops onto the stack.
Released straight after a long carry, a block still tilted in the weld landed on an edge and slid ~5 mm
(the old 3-keyframe expert aimed each level over the block below, so the stack drifted out of the
column by the fourth block); that, and the hand knocking the stack over while grasping a block next to
it, were the expert's failures.

Measured (2026-12-16, CPU, 32 seeds per variation): this expert 97-100% per variation (190/192) in a
C-MuJoCo replica of env.step (same model, controller plan, welds and grasp rule; not MJX); in MJX only
an earlier draft of it on 16 seeds of the two count-4 variations (31/32). The remaining replica
failures: a released top block that stays ~7-13 mm above its level (tilted on the stack) and is then
knocked off as the hand leaves.

The scene runs 8 Newton iterations (`scene_defaults`, as stack_cups). With the scene's 3, in MJX on
CPU (2026-12-18, this expert, 2 seeds per variation, success at any of 18 keyframes) it succeeded in
8/12: the stack was knocked over while the next block was set on it (the 3rd block in two count-4
episodes; in a count-2 one the 2nd block was released 1.4 block heights too high and fell off), and
once the 4th block was not on the stack when the keyframes ran out.
With 8 (MJX on CPU, 2026-12-18, jit + scan over vmap'd env.step, 17 keyframes, the 6 variations in
turn): right arm 48/48 (seeds 0-47), left arm 12/12 (seeds 0-11); deepest overlap of two geoms
1.0 mm (a finger in a held block). benchmarks/task_success has not been run with 8 iterations.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
COLOURS = ("red", "blue")
COUNTS = (2, 3, 4)
BLOCKS_PER_COLOUR = max(COUNTS)
VARIATIONS = tuple((n, c) for n in COUNTS for c in range(len(COLOURS)))
_KEYFRAMES_PER_BLOCK = 4


def block_names() -> tuple[str, ...]:
  return tuple(f"block_{c}{i}" for c in COLOURS for i in range(BLOCKS_PER_COLOUR))


@base.register
class StackBlocks(base.Task):
  name = "stack_blocks"
  kind = "unimanual"
  num_expert_steps = _KEYFRAMES_PER_BLOCK * max(COUNTS)
  # With the scene's 3 Newton iterations, MJX knocked stacks over as the next block was set on them
  # (8 of 12 episodes succeeded, 2026-12-18); with 8, as stack_cups, 12 of 12 (see the docstring).
  scene_defaults = {"solver_iterations": 8}

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "block_half": 0.02,
        "grid_x": (0.02, 0.14, 0.26, 0.38),   # layout frame: slot centres
        "grid_y": (-0.2, -0.08, 0.04),
        "jitter": 0.015,
        "block_yaw": (-0.6, 0.6),
        "target_half": 0.04,
        "target_yaw_jitter": 0.3,
        "success_half": 0.025,         # block centre within this of the target's centre (x and y)
        "level_tol": 0.008,
        # expert
        "approach": 0.08,
        "grasp_switch": 0.1,           # the other finger pair only when clearly less towards the stack
        "stack_clearance": 0.15,       # ... and only for blocks this close to it (hand half length
                                       # 0.095 + block half diagonal 0.028 + margin)
        "hover": 0.03,                 # the carry ends this far above the release pose
        "drop": 0.006,                 # release height above the resting pose
    }

  def instructions(self):
    return tuple(f"stack {n} {COLOURS[c]} blocks" for n, c in VARIATIONS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    h, th = c["block_half"], c["target_half"]
    if len(c["grid_x"]) * len(c["grid_y"]) < 1 + len(block_names()):
      raise ValueError(f"stack_blocks: the grid needs at least {1 + len(block_names())} slots, got "
                       f"{len(c['grid_x'])} x {len(c['grid_y'])}")
    target = f"""
    <body name="target" pos="0 0 {T + 0.0005}">
      {_arm_frame.placement_joints("target", damping=10.0)}
      <geom name="target_geom" class="visual" type="box" size="{th:g} {th:g} 0.0005" mass="0.1"
            rgba="0.2 0.7 0.25 1"/>
    </body>"""
    blocks = "".join(f"""
    <body name="{n}" pos="{0.05 * i:g} 0.4 {T + h:g}">
      <freejoint/>
      <geom name="{n}_geom" class="object" type="box" size="{h:g} {h:g} {h:g}" density="500"
            rgba="{base.NAMED_RGBA[n[6:-1]]}"/>
    </body>""" for i, n in enumerate(block_names()))
    return scene_lib.TaskAssets(worldbody=target + blocks, graspable=block_names())

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    names = block_names()
    self._block = jnp.array([bound.body(n) for n in names]).reshape(len(COLOURS), BLOCKS_PER_COLOUR)
    self._block_qpos = [bound.free_qpos(n) for n in names]
    self._slot = jnp.array([bound.slot(n) for n in names]).reshape(len(COLOURS), BLOCKS_PER_COLOUR)
    self._target = bound.body("target")
    self._target_placement = _arm_frame.placement_qpos(bound, "target")
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    h = c["block_half"]
    k_perm, k_jit, k_yaw, k_tyaw = jax.random.split(rng, 4)
    gx, gy = jnp.meshgrid(jnp.asarray(c["grid_x"]), jnp.asarray(c["grid_y"]))
    slots = jnp.stack([gx.ravel(), gy.ravel()], axis=-1)
    order = jax.random.permutation(k_perm, slots.shape[0])
    n = len(self._block_qpos)
    jitter = base.uniform(k_jit, -c["jitter"], c["jitter"], (n, 2))
    yaws = base.uniform(k_yaw, *c["block_yaw"], (n,))
    target_yaw = base.uniform(k_tyaw, -c["target_yaw_jitter"], c["target_yaw_jitter"])
    qpos = _arm_frame.set_placement(qpos, self._target_placement, self.frame.xy(slots[order[0]]),
                                    _arm_frame.wrap(self.frame.yaw(target_yaw)))
    for i, adr in enumerate(self._block_qpos):
      xy = self.frame.xy(slots[order[1 + i]] + jitter[i])
      pose = jnp.concatenate([xy, jnp.array([T + h]), base.yaw_quat(self.frame.yaw(yaws[i]))])
      qpos = qpos.at[adr:adr + 7].set(pose)
    return qpos, {}

  @staticmethod
  def count_and_colour(variation):
    table = jnp.array(VARIATIONS, jnp.int32)
    return table[variation, 0], table[variation, 1]

  def stack_levels(self, data) -> tuple[jax.Array, jax.Array]:
    """(in_column [C, N] bool, level [C, N] int: the stack level a block rests at, -1 if none)."""
    c = self.config
    h = c["block_half"]
    pos = data.xpos[self._block]                                              # [C, N, 3]
    rot = data.xmat[self._target].reshape(3, 3)
    local = jnp.einsum("ji,cnj->cni", rot, pos - data.xpos[self._target])
    in_column = jnp.all(jnp.abs(local[..., :2]) <= c["success_half"], axis=-1)
    height = (pos[..., 2] - T - h) / (2 * h)                                  # 0, 1, 2, ... when resting
    level = jnp.round(height).astype(jnp.int32)
    resting = jnp.abs(pos[..., 2] - (T + h + 2 * h * level)) <= c["level_tol"]
    return in_column, jnp.where(resting & (level >= 0), level, -1)

  def success(self, data, info):
    count, colour = self.count_and_colour(info["variation"])
    in_column, level = self.stack_levels(data)
    mine, lv = in_column[colour], level[colour]                              # [N]
    filled = jnp.array([jnp.any(mine & (lv == l)) for l in range(BLOCKS_PER_COLOUR)])
    levels_ok = jnp.all(filled == (jnp.arange(BLOCKS_PER_COLOUR) < count))
    exactly = jnp.sum(mine) == count
    held = jnp.any(info["held"][:, None] == self._slot[colour][None, :])
    return levels_ok & exactly & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    h = c["block_half"]
    count, colour = self.count_and_colour(info["variation"])
    per = _KEYFRAMES_PER_BLOCK
    l = jnp.clip(k // per, 0, count - 1)
    phase = k % per
    body = self._block[colour][l]
    block = data.xpos[body]
    block_yaw = _yaw(data.xmat[body].reshape(3, 3))
    target = data.xpos[self._target]
    target_yaw = _yaw(data.xmat[self._target].reshape(3, 3))
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    # Grasp: fingers across a pair of faces (yaw = the block's yaw mod 90 deg). Of the two pairs, the
    # one whose finger axis (the long axis of the hand) points less towards the stack, so that the
    # hand, its underside 4.5 cm above the TCP, does not sweep into a stack of two or more blocks
    # next to the block; each pair at its wrist yaw closest to the natural one.
    yaw_a = _arm_frame.closest_equivalent_yaw(block_yaw, natural, jnp.pi / 2)   # within 45 deg
    yaw_b = _arm_frame.closest_equivalent_yaw(yaw_a + jnp.pi / 2, natural)      # 45 .. 90 deg off
    to_stack = target[:2] - block[:2]
    to_stack = to_stack / jnp.maximum(jnp.linalg.norm(to_stack), 1e-6)
    along = lambda yaw: jnp.abs(jnp.sin(yaw) * to_stack[0] - jnp.cos(yaw) * to_stack[1])
    # Only where that stack is there and near (the other pair can turn the wrist 90 deg from its
    # natural yaw, which some far blocks cannot be reached with).
    near = (l >= 2) & (jnp.linalg.norm(target[:2] - block[:2]) < c["stack_clearance"])
    grasp_yaw = jnp.where(near & (along(yaw_b) < along(yaw_a) - c["grasp_switch"]), yaw_b, yaw_a)
    down = base.top_down_quat(grasp_yaw)
    above = block + jnp.array([0.0, 0.0, c["approach"]])
    # Placing: the block's centre over the target's centre at its level, its faces lined up with the
    # target's (turned by the multiple of 90 deg that brings the wrist nearest its natural yaw), first
    # `hover` above its release height (a lifted carry), then, re-aimed from where the block sits in
    # the hand now that it has settled, straight down to `drop` above it and open.
    hand_yaw = _yaw(tcp_rot)
    reference = jnp.where(phase == 2, _arm_frame.wrap(natural - hand_yaw), 0.0)
    delta = _arm_frame.closest_equivalent_yaw(target_yaw - block_yaw, reference, jnp.pi / 2)
    rot = _arm_frame.rotz(delta)
    rest = jnp.concatenate([target[:2], jnp.array([T + h + 2 * h * l + c["drop"]])])
    lift = jnp.where(phase == 2, c["hover"], 0.0)
    place = rest + jnp.array([0.0, 0.0, 1.0]) * lift + rot @ (tcp - block)
    place_quat = robot.mat_to_quat(rot @ tcp_rot)
    pos = jnp.stack([above, block, place, place])[phase]
    quat = jnp.stack([down, down, place_quat, place_quat])[phase]
    grip = jnp.where((phase == 1) | (phase == 2), 0.0, 1.0)
    ignore = jnp.where((phase == 0) | (phase == 2), 0.0, 1.0)
    # After the last block (the episode has succeeded by then): lift straight up.
    done = k >= per * count
    pos = jnp.where(done, tcp + jnp.array([0.0, 0.0, c["approach"]]), pos)
    quat = jnp.where(done, robot.mat_to_quat(tcp_rot), quat)
    grip = jnp.where(done, 1.0, grip)
    ignore = jnp.where(done, 1.0, ignore)
    return _arm_frame.arm_action(pos, quat, grip, ignore)


def _yaw(rot):
  """Yaw of a frame's x axis (rot [3, 3], columns = axes) about world z."""
  return jnp.arctan2(rot[1, 0], rot[0, 0])
