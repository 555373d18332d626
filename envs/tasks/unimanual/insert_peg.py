"""`insert_peg`: "put the ring on the {colour} spoke" (RLBench insert_onto_square_peg). Unimanual.

Colours per episode, as in RLBench's 20-colour tasks (_colours): the spoke the instruction names is
drawn in the variation's colour, the two others in random other colours.

Scene: a base plate (a fixture on placement joints, see _arm_frame) on the far side of the table
carrying three vertical square spokes (box colliders, `spoke_half`) in a row, `spoke_spacing` apart;
and a square ring (free, graspable: four box bars, `bar_half`, round a square hole of half width
`ring_inner`) lying flat on the near side. The hole is wide (3 cm clearance round a spoke): the finger
inside the ring has to pass beside the spoke, both closed and opening (a finger is 2 cm wide along
the bar, and the grasp is `grasp_side` off the bar's middle). A first version with 1 cm clearance
and 10 cm spokes released the ring with the fingertips above the spoke's top: it fell 9 cm (8 of 8
threaded, but one tilted while falling and succeeded a keyframe late, and a landing ring overlapped
the plate by 8.1 mm).

Placement: the plate jitters in x and y; the ring in x, y and yaw (any yaw: it is square).

Variations (20): the named spoke's colour, COLOURS[v]; which of the three spokes has it is random,
the other two take random other colours (they may repeat among themselves).

Success: the ring is on the named spoke (the one of the instruction's colour): its centre within
`centre_tol` of the spoke's axis in xy (a threaded ring can sit up to the clearance off the axis in
both its x and y; a ring not round the spoke is at least 5.6 cm off it), its bottom between the
plate's top and the spoke's top, level (its z axis' vertical component at least `level_cos`), and no
gripper holds it.

Expert (5 keyframes; from the current poses, like RLBench's waypoints):
  0. above the grasp point (`approach`), gripper open, top-down, fingers across a bar: of the four
     equivalent wrist yaws (the ring is square) the one nearest the arm's natural one; the bar on
     the fingers' +y side, `grasp_side` from its middle towards the hand's -x;
  1. straight down (TCP `grasp_height` above the bar's mid-plane) and close: weld;
  2. carry it (lifted path) to `hover` above the spoke, the ring's centre over the spoke's axis,
     the hand turned (by at most pi/4) to the yaw nearest the natural one that squares the ring with
     the spoke (the hand's target follows from where the ring sits in the hand now);
  3. straight down until the TCP is `lower_to` below the spoke's top (the hand's bottom, 4.5 cm above
     the TCP, then clears the spokes' tops by 1 cm): the ring is 4.3 cm down the spoke;
  4. open: released, the ring drops the last 3.7 cm onto the plate.
For an instruction whose colour no spoke has (the expert of another episode's instruction), it holds
still.

Measured (MJX on CPU, 2026-12-18, 8 episodes of 8 variations per seed): right arm 224/224 successes
after keyframe 4 (28 seeds: 26 of 8 random variations, 2 of 8 spread ones), left arm 32/32 (4 seeds);
every ring welded at keyframe 1; deepest overlap of two geoms 0.8 mm (a finger in the ring), the
plate shoved 0.00 mm; at the hover the ring's centre was within 1.3 mm of the spoke's axis (16
episodes looked at).
benchmarks/task_success has not been run on it yet (20 variations x 32 seeds).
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
NUM_SPOKES = 3


@base.register
class InsertPeg(base.Task):
  name = "insert_peg"
  kind = "unimanual"
  num_expert_steps = 5

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,             # see _arm_frame.acting_arm (None: the env's, else right)
        "spoke_half": (0.008, 0.04),    # half width, half height
        "spoke_spacing": 0.1,
        "plate_half": (0.16, 0.055, 0.005),
        "plate_x": (0.14, 0.26),        # layout frame: the plate's (middle spoke's) centre
        "plate_y": (0.04, 0.1),
        "ring_inner": 0.038,            # half width of the hole: a finger fits beside a spoke in it
        "bar_half": (0.01, 0.01),       # a bar's half width, half height
        "ring_x": (0.14, 0.26),
        "ring_y": (-0.17, -0.12),
        "centre_tol": 0.045,            # a threaded ring's centre is up to ~0.042 off the axis
        "level_cos": 0.95,
        # expert
        "approach": 0.08,
        "grasp_height": -0.002,         # TCP above the bar's mid-plane when grasping
        "grasp_side": 0.022,            # TCP this far from the bar's middle along it (towards hand -x)
        "hover": 0.03,                  # ring bottom above the spoke's top before going down
        "lower_to": 0.035,              # TCP this far below the spoke's top when released (the hand's
                                        # bottom, 0.045 above the TCP, then 1 cm above the spokes)
    }

  def instructions(self):
    return tuple(f"put the ring on the {c} spoke" for c in COLOURS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    (sw, sh), (px, py, ph) = c["spoke_half"], c["plate_half"]
    inner, (bw, bh) = c["ring_inner"], c["bar_half"]
    if not inner > sw:
      raise ValueError(f"insert_peg: ring_inner must exceed spoke_half[0], got {inner}, {sw}")
    if not px >= c["spoke_spacing"] + inner + 2 * bw:
      raise ValueError(f"insert_peg: plate_half[0] must be at least spoke_spacing + the ring's half width "
                       f"(a ring on an outer spoke lies on the plate), got {px}")
    spokes = "".join(
        f'<geom name="spoke_{i}" class="furniture" type="box" pos="{(i - 1) * c["spoke_spacing"]:g} 0 '
        f'{2 * ph + sh:g}" size="{sw:g} {sw:g} {sh:g}" mass="0.1" rgba="0.8 0.8 0.8 1"/>'
        for i in range(NUM_SPOKES))
    plate = f"""
    <body name="plate" pos="0 0 {T}">
      {_arm_frame.placement_joints("plate")}
      <geom name="plate_geom" class="furniture" type="box" pos="0 0 {ph:g}" size="{px:g} {py:g} {ph:g}"
            mass="1" rgba="0.35 0.3 0.25 1"/>
      {spokes}
    </body>"""
    # Two bars along x over the whole width, two along y between them.
    r = inner + bw
    bars = [(0, r, inner + 2 * bw, bw), (0, -r, inner + 2 * bw, bw), (r, 0, bw, inner), (-r, 0, bw, inner)]
    ring = "".join(
        f'<geom name="ring_bar{i}" class="object" type="box" pos="{x:g} {y:g} 0" '
        f'size="{hx:g} {hy:g} {bh:g}" density="500" rgba="0.55 0.55 0.58 1"/>'
        for i, (x, y, hx, hy) in enumerate(bars))
    body = f"""
    <body name="ring" pos="0.2 -0.17 {T + bh:g}">
      <freejoint/>
      {ring}
    </body>"""
    return scene_lib.TaskAssets(worldbody=plate + body, graspable=("ring",))

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._plate = bound.body("plate")
    self._plate_placement = _arm_frame.placement_qpos(bound, "plate")
    self._spoke = jnp.array([bound.geom(f"spoke_{i}") for i in range(NUM_SPOKES)])
    self.coloured_geoms = self._spoke
    self._ring = bound.body("ring")
    self._ring_qpos = bound.free_qpos("ring")
    self._ring_slot = bound.slot("ring")
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 6)
    colour = _colours.named_and_other(k[0], variation, count=NUM_SPOKES)
    plate = jnp.array([base.uniform(k[1], *c["plate_x"]), base.uniform(k[2], *c["plate_y"])])
    qpos = _arm_frame.set_placement(qpos, self._plate_placement, f.xy(plate), _arm_frame.wrap(f.yaw(0.0)))
    ring = jnp.array([base.uniform(k[3], *c["ring_x"]), base.uniform(k[4], *c["ring_y"])])
    ring_yaw = base.uniform(k[5], -jnp.pi, jnp.pi)
    qpos = qpos.at[self._ring_qpos:self._ring_qpos + 7].set(jnp.concatenate([
        f.xy(ring), jnp.array([T + c["bar_half"][1]]), base.yaw_quat(ring_yaw)]))
    return qpos, {"colour": colour, "geom_rgba": jnp.asarray(_colours.RGBA)[colour]}

  def named_spoke(self, info):
    """(index of the spoke of the instruction's colour, whether there is one)."""
    return _colours.index_of_colour(info["task"]["colour"], info["variation"])

  def spoke_top(self, data, spoke_index):
    """World xyz of that spoke's top centre."""
    return data.geom_xpos[self._spoke[spoke_index]] + jnp.array([0.0, 0.0, self.config["spoke_half"][1]])

  def threaded(self, data, spoke_index) -> jax.Array:
    """The ring hangs on that spoke (held or not): centred on its axis, its bottom below the spoke's
    top and not below the plate, level."""
    c = self.config
    ring = data.xpos[self._ring]
    top = self.spoke_top(data, spoke_index)
    plate_top = data.xpos[self._plate][2] + 2 * c["plate_half"][2]
    bottom = ring[2] - c["bar_half"][1]
    centred = jnp.linalg.norm(ring[:2] - top[:2]) <= c["centre_tol"]
    level = data.xmat[self._ring].reshape(3, 3)[2, 2] >= c["level_cos"]
    return centred & (bottom < top[2]) & (bottom > plate_top - 0.005) & level

  def success(self, data, info):
    named, present = self.named_spoke(info)
    held = jnp.any(info["held"] == self._ring_slot)
    return present & self.threaded(data, named) & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    hold = robot.mat_to_quat(tcp_rot)
    ring = data.xpos[self._ring]
    ring_yaw = _arm_frame.yaw_of(data.xmat[self._ring].reshape(3, 3))
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    # The ring is square: four grasp yaws (TCP x along a bar); the one nearest the natural wrist yaw,
    # at the bar on the fingers' +y side.
    grasp_yaw = _arm_frame.closest_equivalent_yaw(ring_yaw, natural, jnp.pi / 2)
    along = jnp.array([jnp.cos(grasp_yaw), jnp.sin(grasp_yaw), 0.0])
    across = jnp.array([jnp.sin(grasp_yaw), -jnp.cos(grasp_yaw), 0.0])
    grasp = (ring + (c["ring_inner"] + c["bar_half"][0]) * across - c["grasp_side"] * along
             + jnp.array([0.0, 0.0, c["grasp_height"]]))
    # Carried, the hand turns to the yaw (of the four equivalent ones, the one nearest the natural)
    # that squares the ring with the spokes: the finger inside the ring then passes beside the spoke.
    plate_yaw = _arm_frame.yaw_of(data.xmat[self._plate].reshape(3, 3))
    turn = _arm_frame.rotz(_arm_frame.wrap(
        _arm_frame.closest_equivalent_yaw(plate_yaw, natural, jnp.pi / 2) - _arm_frame.yaw_of(tcp_rot)))
    in_hand = turn @ (tcp - ring)
    named, present = self.named_spoke(info)
    top = self.spoke_top(data, named)
    hover = top + jnp.array([0.0, 0.0, c["hover"] + c["bar_half"][1]]) + in_hand
    lowered = jnp.concatenate([top[:2] + in_hand[:2], top[2:] - c["lower_to"]])
    carried = robot.mat_to_quat(turn @ tcp_rot)
    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    pos = jnp.select([kk == 0, kk == 1, kk == 2, kk == 3],
                     [grasp + jnp.array([0.0, 0.0, c["approach"]]), grasp, hover, lowered], tcp)
    quat = jnp.select([kk <= 1, kk <= 3], [base.top_down_quat(grasp_yaw), carried], hold)
    grip = jnp.where((kk == 0) | (kk == 4), 1.0, 0.0)
    ignore = jnp.where((kk == 0) | (kk == 2), 0.0, 1.0)
    pos, quat, grip = _arm_frame.hold_still_unless(present, pos, quat, grip, tcp, hold)
    return _arm_frame.arm_action(pos, quat, grip, ignore)
