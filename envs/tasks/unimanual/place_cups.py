"""`place_cups`: "place {n} cups on the cup holder" (RLBench place_cups). Unimanual.

Scene: a cup holder (a fixture on placement joints, see _arm_frame) on the far side of the table: a
base plate carrying three vertical square pegs (box colliders, `peg_half`) in a row along the layout
x, `peg_spacing` apart, standing near the plate's far edge; and three mugs (free, graspable
`object`s) standing upright in a row on the near half. RLBench's holder is a mug tree on which mugs
hang by their handles from slanted spokes; here the mugs hang on vertical pegs and stand on the
plate: a mug is a square, open-topped cup of boxes as in stack_cups (four walls, 2 `half_width`
wide outside, `height` tall, and a heavy floor plate; origin at the centre of its bottom) with a
handle on its local +x wall: a square loop of three box bars round a vertical hole (2 `handle_hole`
wide, from the wall's outer face to the far bar), `handle_z` above the mug's bottom. A mug is on the
holder when its handle is threaded over a peg; put there it rests on the plate with the peg through
the handle (the hole leaves 1 cm of clearance round a peg each way), the mug on the near side of the
peg, its handle pointing to the far side. The scene runs 8 Newton iterations (`scene_defaults`, as
stack_cups; not tried with the scene's 3).

Placement: the holder jitters in x and y (no yaw); the mugs stand in three slots along the layout x
(`slot_x`) at a random row y, which mug in which slot random, each jittered by +- `jitter` in x and y
and turned by up to +- `yaw_jitter` from the handle pointing to the far side.

Variations (3): variation v asks for v + 1 cups, with RLBench's words ("place 1 cup on the cup
holder", "place 2 cups ...", "place 3 cups ...").

Success: exactly v + 1 pegs carry a mug and no gripper holds a mug. (RLBench checks the first
v + 1 cups on their spokes.) The counts are nested: the expert of a larger count passes through the
smaller count's goal (v + 1 mugs released on pegs) and succeeds there, as in RLBench; "exactly"
makes only its final state fail. (The other-instruction test gives this task a smaller count's
expert, see NESTED_COUNTS in tests/test_tasks_unimanual.py.) A mug is
on a peg when its handle's hole centre is within `centre_tol` of the peg's axis in xy (a threaded
handle is at most 1.4 cm off it; a handle beside the peg at least 3.2 cm), the handle's bottom is
below the peg's top and not below the plate's top, and the mug is upright (its axis within
acos(`upright_cos`) of the vertical).

Expert (6 keyframes per mug, mugs 0, 1, 2 in order, 18; mug i goes to the peg matching its slot, so
carried mugs never pass over placed ones; from the current poses, like RLBench's waypoints):
  6i.   above the wall opposite the handle (`approach`), gripper open, top-down with the fingers
        across that wall (along the handle's direction; of the two equivalent wrist yaws the one
        nearest the natural one plus a quarter turn: joint 7 ~ -0.8, mid-range); lifted path;
  6i+1. straight down, the TCP `grasp_depth` below the rim inside the wall, and close: weld;
  6i+2. carry it (lifted path) to `hover` above its release pose: upright (levelled against the
        weld's sag), the handle turned to the far side (the holder's yaw + pi/2), the hole's centre
        over the peg's axis; the hand's target follows from where the mug sits in the hand now
        (target = mug target + turn @ (tcp - mug));
  6i+3. straight down, re-aimed from the pose now, until the mug's bottom is `drop` above the plate
        (the handle's bottom then 3.2 cm below the peg's top, its top 0.8 cm below it);
  6i+4. open: released, it drops onto the plate;
  6i+5. the hand straight up by `approach`.
For a variation asking for fewer than three cups the keyframes of the mugs not asked for hold still
(the current pose, gripper open).

Measured (MJX on CPU, 2026-12-18, jit + scan over vmap'd env.step, 19 keyframes, the 3 variations
in turn): right arm 24/24 (seeds 0-23), left arm 6/6 (seeds 0-5), success from the last asked
mug's release (keyframe 4, 10 or 16) on and still at keyframe 18; deepest overlap of two geoms in
any keyframe 0.36 mm (a finger on a held wall); in right-arm seeds 6-23 and the left-arm episodes
the 48 placed handles' hole centres were within 3.1 mm (mean 0.7) of their pegs' axes and the
holder moved < 0.01 mm (not measured for right-arm seeds 0-5); IK residual <= 2 mm in every
keyframe but one grasp (right arm, seed 23: 12 mm; the mug was still welded and placed).
benchmarks/task_success has not been run on it yet.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame
from envs.tasks.unimanual import stack_cups

T = scene_lib.TABLE_HEIGHT
MUGS = ("mug_a", "mug_b", "mug_c")
NUM_PEGS = 3
STEPS_PER_MUG = 6


@base.register
class PlaceCups(base.Task):
  name = "place_cups"
  kind = "unimanual"
  num_expert_steps = len(MUGS) * STEPS_PER_MUG
  scene_defaults = {"solver_iterations": 8}

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        # mugs
        "half_width": 0.038,           # outer half width
        "height": 0.075,
        "wall_half": 0.003,
        "floor_half": 0.003,
        "floor_density": 1500.0,
        "wall_density": 400.0,
        "handle_hole": 0.018,          # half width of the handle's hole
        "handle_bar": 0.004,           # half thickness of a handle bar
        "handle_half_height": 0.012,
        "handle_z": 0.045,             # the handle's centre above the mug's bottom
        "slot_x": (0.05, 0.2, 0.35),   # layout frame: the mugs' three slots
        "row_y": (-0.19, -0.13),
        "jitter": 0.015,
        "yaw_jitter": 0.3,
        # holder
        "peg_half": (0.008, 0.035),    # half width, half height (7 cm above the plate)
        "peg_spacing": 0.12,
        "plate_half": (0.17, 0.065, 0.005),
        "plate_back": 0.03,            # the plate reaches this far behind the pegs' axes
        "holder_x": (0.16, 0.24),      # layout frame: the middle peg's foot
        "holder_y": (0.09, 0.13),
        "centre_tol": 0.02,
        "upright_cos": 0.9,
        # expert
        "approach": 0.08,
        "grasp_depth": 0.012,          # TCP below the rim
        "hover": 0.02,                 # the handle's bottom above the peg's top before going down
        "drop": 0.005,                 # the released mug's bottom above the plate
    }

  def instructions(self):
    return ("place 1 cup on the cup holder",) + tuple(
        f"place {n} cups on the cup holder" for n in range(2, len(MUGS) + 1))

  # ---------------------------------------------------------------------------------------------
  @property
  def hole_local(self):
    """The handle hole's centre in a mug's frame."""
    c = self.config
    return jnp.array([c["half_width"] + c["handle_hole"], 0.0, c["handle_z"]])

  def assets(self):
    c = self.config
    w, t = c["half_width"], c["wall_half"]
    hole, b, hh, hz = c["handle_hole"], c["handle_bar"], c["handle_half_height"], c["handle_z"]
    (pw, ph), (px, py, pz) = c["peg_half"], c["plate_half"]
    if not 2 * w - 3 * t > robot.FINGER_MAX + 0.016 + 0.003:
      raise ValueError(f"place_cups: half_width {w} leaves the open inner finger no room in the mug")
    if not hole > pw:
      raise ValueError(f"place_cups: handle_hole must exceed peg_half[0], got {hole}, {pw}")
    if not hz + hh < 2 * ph:
      raise ValueError("place_cups: the handle of a mug on the plate must be below the peg's top")
    if not c["peg_spacing"] > 2 * w + 0.02:
      raise ValueError(f"place_cups: peg_spacing {c['peg_spacing']} leaves mugs on the holder no room")
    pegs = "".join(
        f'<geom name="peg_{i}" class="furniture" type="box" pos="{(i - 1) * c["peg_spacing"]:g} 0 '
        f'{2 * pz + ph:g}" size="{pw:g} {pw:g} {ph:g}" mass="0.1" rgba="0.75 0.6 0.4 1"/>'
        for i in range(NUM_PEGS))
    plate = f"""
    <body name="holder" pos="0 0 {T}">
      {_arm_frame.placement_joints("holder")}
      <geom name="holder_plate" class="furniture" type="box" pos="0 {c["plate_back"] - py:g} {pz:g}"
            size="{px:g} {py:g} {pz:g}" mass="1" rgba="0.45 0.35 0.25 1"/>
      {pegs}
    </body>"""
    # The handle: two side bars from the +x wall's outer face out, a far bar across their ends.
    handle = {"handle_l": (f"{w + hole:g} {hole + b:g}", f"{hole:g} {b:g} {hh:g}"),
              "handle_r": (f"{w + hole:g} {-hole - b:g}", f"{hole:g} {b:g} {hh:g}"),
              "handle_far": (f"{w + 2 * hole + b:g} 0", f"{b:g} {hole + 2 * b:g} {hh:g}")}
    mugs = []
    for i, mug in enumerate(MUGS):
      geoms = stack_cups.cup_geoms(mug, c, "0.9 0.9 0.85 1")
      for part, (xy, size) in handle.items():
        geoms.append(f'<geom name="{mug}_{part}" class="object" type="box" pos="{xy} {hz:g}" size="{size}" '
                     f'density="{c["wall_density"]:g}" rgba="0.9 0.9 0.85 1"/>')
      mugs.append(f"""
    <body name="{mug}" pos="{0.05 + 0.15 * i:g} -0.15 {T}">
      <freejoint/>
      {"".join(geoms)}
    </body>""")
    return scene_lib.TaskAssets(worldbody=plate + "".join(mugs), graspable=MUGS)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._holder = bound.body("holder")
    self._holder_placement = _arm_frame.placement_qpos(bound, "holder")
    self._peg = jnp.array([bound.geom(f"peg_{i}") for i in range(NUM_PEGS)])
    self._mug = jnp.array([bound.body(mug) for mug in MUGS])
    self._mug_qpos = [bound.free_qpos(mug) for mug in MUGS]
    self._mug_slot = jnp.array([bound.slot(mug) for mug in MUGS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 6)
    holder = jnp.array([base.uniform(k[0], *c["holder_x"]), base.uniform(k[1], *c["holder_y"])])
    qpos = _arm_frame.set_placement(qpos, self._holder_placement, f.xy(holder), _arm_frame.wrap(f.yaw(0.0)))
    slot = jax.random.permutation(k[2], len(MUGS))        # mug i stands in slot[i], goes to peg slot[i]
    xs = jnp.asarray(c["slot_x"])[slot]
    row = base.uniform(k[3], *c["row_y"])
    jitter = base.uniform(k[4], -c["jitter"], c["jitter"], (len(MUGS), 2))
    yaw = jnp.pi / 2 + base.uniform(k[5], -c["yaw_jitter"], c["yaw_jitter"], (len(MUGS),))
    for i, adr in enumerate(self._mug_qpos):
      xy = f.xy(jnp.stack([xs[i], row]) + jitter[i])
      qpos = qpos.at[adr:adr + 7].set(jnp.concatenate([
          xy, jnp.array([T]), base.yaw_quat(_arm_frame.wrap(f.yaw(yaw[i])))]))
    return qpos, {"peg": slot.astype(jnp.int32)}

  def plate_top(self, data):
    return data.xpos[self._holder][2] + 2 * self.config["plate_half"][2]

  def peg_tops(self, data):
    """World xyz [3, 3] of the pegs' top centres."""
    return data.geom_xpos[self._peg] + jnp.array([0.0, 0.0, self.config["peg_half"][1]])

  def holes(self, data):
    """World xyz [3 mugs, 3] of the handle holes' centres."""
    rot = data.xmat[self._mug].reshape(-1, 3, 3)
    return data.xpos[self._mug] + rot @ self.hole_local

  def on_peg(self, data) -> jax.Array:
    """bool [3 mugs, 3 pegs]: the mug's handle is threaded over the peg (held or not)."""
    c = self.config
    hole = self.holes(data)
    tops = self.peg_tops(data)
    bottom = hole[:, 2] - c["handle_half_height"]
    centred = jnp.linalg.norm(hole[:, None, :2] - tops[None, :, :2], axis=-1) <= c["centre_tol"]
    upright = data.xmat[self._mug].reshape(-1, 3, 3)[:, 2, 2] >= c["upright_cos"]
    low = (bottom[:, None] < tops[None, :, 2]) & (bottom[:, None] > self.plate_top(data) - 0.005)
    return centred & low & upright[:, None]

  def num_placed(self, data) -> jax.Array:
    """How many pegs carry a mug."""
    return jnp.sum(jnp.any(self.on_peg(data), axis=0))

  def success(self, data, info):
    held = jnp.any(info["held"][:, None] == self._mug_slot[None])
    return (self.num_placed(data) == info["variation"] + 1) & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    i, phase = kk // STEPS_PER_MUG, kk % STEPS_PER_MUG
    active = i <= info["variation"]
    pos = data.xpos[self._mug[i]]
    rot = data.xmat[self._mug[i]].reshape(3, 3)
    mug_yaw = _arm_frame.yaw_of(rot)
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    tcp_quat = robot.mat_to_quat(tcp_rot)

    # Grasp the wall opposite the handle, the fingers (TCP y) along the mug's x; of the two wrist
    # yaws the one nearest a quarter turn past the natural one (joint 7 ~ -0.8, mid-range).
    grasp_yaw = _arm_frame.closest_equivalent_yaw(mug_yaw + jnp.pi / 2, natural + jnp.pi / 2, jnp.pi)
    local = jnp.array([c["wall_half"] - c["half_width"], 0.0, c["height"] - c["grasp_depth"]])
    grasp = pos + rot @ local
    down = base.top_down_quat(grasp_yaw)

    # Place: upright, handle towards the holder's far side, hole over the peg's axis.
    holder_yaw = _arm_frame.yaw_of(data.xmat[self._holder].reshape(3, 3))
    turn = _arm_frame.wrap(holder_yaw + jnp.pi / 2 - mug_yaw)
    turned = _arm_frame.rotz(turn) @ _arm_frame.level(rot[:, 2])
    peg = self.peg_tops(data)[info["task"]["peg"][i]]
    target = jnp.concatenate([peg[:2], self.plate_top(data)[None] + c["drop"]])
    target = target - (turned @ rot @ self.hole_local) * jnp.array([1.0, 1.0, 0.0])
    place = target + turned @ (tcp - pos)
    place_quat = robot.mat_to_quat(turned @ tcp_rot)
    # The hover: the handle's bottom `hover` above the peg's top.
    lift = peg[2] + c["hover"] - (target[2] + c["handle_z"] - c["handle_half_height"])
    up = jnp.array([0.0, 0.0, c["approach"]])

    pos_k = jnp.stack([grasp + up, grasp, place + jnp.array([0.0, 0.0, lift]), place, tcp, tcp + up])[phase]
    quat_k = jnp.stack([down, down, place_quat, place_quat, tcp_quat, tcp_quat])[phase]
    grip = jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 1.0])[phase]
    ignore = jnp.array([0.0, 1.0, 0.0, 1.0, 1.0, 1.0])[phase]
    pos_k, quat_k, grip = _arm_frame.hold_still_unless(active, pos_k, quat_k, grip, tcp, tcp_quat)
    return _arm_frame.arm_action(pos_k, quat_k, grip, ignore)
