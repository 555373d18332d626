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

Expert (3 keyframes per block, 12 at most; closed loop from the current poses): for the l-th named
block (in index order):
  3l.   above it (`approach`), gripper open, top-down, wrist yaw = the block's yaw (mod 90 deg) closest
        to the arm's natural yaw; lifted joint path;
  3l+1. straight down (TCP at the block's centre) and close: weld;
  3l+2. carry it (lifted path) onto the stack: its centre over the target's centre (level 0) or the
        block below (level l > 0), `drop` above its resting height, turned so that its faces line up
        with the target's; open: it drops onto the stack.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
COLOURS = ("red", "blue")
_RGBA = {"red": "0.85 0.15 0.15 1", "blue": "0.2 0.35 0.85 1"}
COUNTS = (2, 3, 4)
BLOCKS_PER_COLOUR = max(COUNTS)
VARIATIONS = tuple((n, c) for n in COUNTS for c in range(len(COLOURS)))


def block_names() -> tuple[str, ...]:
  return tuple(f"block_{c}{i}" for c in COLOURS for i in range(BLOCKS_PER_COLOUR))


@base.register
class StackBlocks(base.Task):
  name = "stack_blocks"
  kind = "unimanual"
  num_expert_steps = 3 * max(COUNTS)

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
        "drop": 0.004,                 # release height above the resting pose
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
            rgba="{_RGBA[n[6:-1]]}"/>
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
    l = jnp.clip(k // 3, 0, count - 1)
    phase = k % 3
    blocks = self._block[colour]
    body = blocks[l]
    block = data.xpos[body]
    block_x = data.xmat[body].reshape(3, 3)[:, 0]
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    grasp_yaw = _arm_frame.closest_equivalent_yaw(jnp.arctan2(block_x[1], block_x[0]), natural,
                                                  period=jnp.pi / 2)
    down = base.top_down_quat(grasp_yaw)
    above = block + jnp.array([0.0, 0.0, c["approach"]])
    # Where it goes: over the target (level 0) or the block below, faces lined up with the target.
    target = data.xpos[self._target]
    below = data.xpos[blocks[jnp.maximum(l - 1, 0)]]
    spot = jnp.where(l == 0, target, below)[:2]
    place = jnp.concatenate([spot, jnp.array([T + h + 2 * h * l + c["drop"]])])
    target_x = data.xmat[self._target].reshape(3, 3)[:, 0]
    delta = _arm_frame.closest_equivalent_yaw(
        jnp.arctan2(target_x[1], target_x[0]) - jnp.arctan2(block_x[1], block_x[0]), 0.0, jnp.pi / 2)
    rot = _arm_frame.rotz(delta)
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    carry = place + rot @ (tcp - block)
    carry_quat = robot.mat_to_quat(rot @ tcp_rot)
    pos = jnp.stack([above, block, carry])[phase]
    quat = jnp.stack([down, down, carry_quat])[phase]
    grip = jnp.where(phase == 1, 0.0, 1.0)
    ignore = jnp.where(phase == 1, 1.0, 0.0)
    # After the last block (the episode has succeeded by then): lift straight up.
    done = k >= 3 * count
    pos = jnp.where(done, tcp + jnp.array([0.0, 0.0, c["approach"]]), pos)
    quat = jnp.where(done, robot.mat_to_quat(tcp_rot), quat)
    ignore = jnp.where(done, 1.0, ignore)
    return controller_lib.make_action(jnp.stack([pos, pos]), jnp.stack([quat, quat]),
                                      jnp.full(2, grip), jnp.full(2, ignore))
