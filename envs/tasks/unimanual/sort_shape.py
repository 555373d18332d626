"""`sort_shape`: "put the {shape} in the shape sorter" (RLBench place_shape_in_shape_sorter). Unimanual.

Scene: a shape sorter (a fixture on placement joints, see _arm_frame) on the far side of the table:
a hollow box (four walls, no floor: the table is its floor) whose top plate is built of box tiles
leaving a row of five square holes, `hole_spacing` apart along the sorter's x; and five free,
graspable shapes (3.2 cm high, 3.6-4.5 cm across) lying on the near side, one per slot of two
rows (3 + 2). MJX 3.17 has no box-cylinder collider, so every shape is a compound
of boxes, its body origin at mid-height over the centre of its footprint's bounding box:
  cube             one box;
  cylinder         an octagonal prism: four bars through the middle at 0, 45, 90, 135 deg (their
                   union is exactly the octagon);
  triangular prism three bars along the sides of an equilateral triangle (ends cut square, so the
                   corners are blunted by 5 mm) and a small box in the middle;
  star             an eight-armed star: two long bars (a cross) and two shorter diagonal ones;
  moon             a crescent: five bars on a half circle.
Simplification: the five holes are the same square (`hole_half`, 7 mm clearance round the largest
footprint's bounding box squared with the sorter), not each shape's outline, so any shape fits any
hole; which hole a shape goes through does not matter for success either (RLBench's condition is the
shape inside the sorter too).

Placement: the sorter jitters in x, y and yaw (+-0.1 rad); the shapes take the five slots in a random
order, each jittered by +- `jitter` in x and y, at any yaw.

Variations (5): which shape the instruction names, SHAPES[v] (RLBench's order).

Success: the named shape is inside the sorter (its origin within the walls' inner faces in the
sorter's x and y and below the top plate's underside) and no gripper holds it.

Expert (6 keyframes; from the current poses, like RLBench's waypoints):
  0. `approach` above the shape, gripper open, top-down with the fingers across two parallel faces
     (cube, cylinder, star, moon: across the shape's x; the triangle base-to-apex: across its y), of
     the equivalent wrist yaws (the shape's symmetry) the one nearest the arm's natural one;
  1. straight down, the TCP at the footprint's centre `grasp_below` below the shape's top, and close:
     weld (the moon's footprint centre lies in its hollow, within the grasp margin of its bars);
  2. carry it (lifted path) to `hover` above its hole (hole v, counted along the sorter's x; the
     holes are alike), its footprint centre over the hole's centre,
     turned about the vertical to square it with the sorter (of the four turns that do it, the one
     leaving the wrist nearest its natural yaw; the hand's target follows from where the shape sits
     in the hand now);
  3. straight down (re-aimed from the pose now, the smallest squaring turn) until the shape's bottom
     is `insert` below the plate's top: partly in the hole, the fingertips still above the plate;
  4. open: released, it drops into the sorter;
  5. the hand straight up by `approach`.

The scene runs 8 Newton iterations (`scene_defaults`; with 3, see the class).

Measured (MJX on CPU, 2026-12-18, jit + scan over vmap'd env.step, 7 keyframes, variations in
turn): right arm 40/40 (seeds 0-39, 8 episodes per shape), each from keyframe 4 (the release) on
and still at keyframe 6; left arm 10/10 (seeds 0-9), also from keyframe 4 on; every shape welded
at keyframe 1; deepest overlap of two geoms 2.7 mm (a finger on the triangle's blunted apex
corners; the other shapes <= 1.9 mm); the sorter shoved <= 0.01 mm, the other shapes moved <= 0.1
mm; the shape's centre within 3.2 mm of its hole's centre at the hover and within about 1 mm when
lowered (positions printed to 1 mm). benchmarks/task_success has not been run on it yet.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
SHAPES = ("cube", "cylinder", "triangular prism", "star", "moon")
BODIES = tuple(f"shape_{s.split()[0]}" for s in SHAPES)
RGBA = ("0.9 0.2 0.2 1", "0.2 0.6 0.9 1", "0.95 0.75 0.1 1", "0.3 0.75 0.3 1", "0.65 0.35 0.85 1")


def _footprints():
  """Per shape: its boxes as (x, y, half x, half y, yaw) in the shape's frame (origin at the
  bounding box's centre), the grasp-yaw period, and whether the fingers squeeze along its y."""
  t22 = np.tan(np.pi / 8)
  a = 0.02
  cube = [(0.0, 0.0, 0.018, 0.018, 0.0)]
  cylinder = [(0.0, 0.0, a, a * t22, k * np.pi / 4) for k in range(4)]
  # Triangle (side s, inradius r; incentre at the origin before shifting): bars of thickness
  # 2 tb with their outer face on each side, as long as the triangle is wide at depth 2 tb.
  s = 0.048
  r = s / (2 * np.sqrt(3))
  tb = 0.3 * r
  length = s - 2 * (2 * tb) / np.sqrt(3)
  tri = []
  for k in range(3):
    phi = -np.pi / 2 + k * 2 * np.pi / 3           # outward normal of side k (the base: -y)
    n = np.array([np.cos(phi), np.sin(phi)])
    c = (r - tb) * n
    tri.append((c[0], c[1], length / 2, tb, phi + np.pi / 2))
  tri.append((0.0, 0.0, 0.0035, 0.0035, 0.0))
  top = 2 * r - (s - length) / 2 * np.sin(np.pi / 3)  # the blunted apex
  shift = 0.5 * (top - r)
  tri = [(x, y - shift, hx, hy, yaw) for x, y, hx, hy, yaw in tri]
  star = [(0.0, 0.0, 0.022, 0.007, 0.0), (0.0, 0.0, 0.022, 0.007, np.pi / 2),
          (0.0, 0.0, 0.016, 0.004, np.pi / 4), (0.0, 0.0, 0.016, 0.004, 3 * np.pi / 4)]
  # Moon: five bars tangent to a half circle of radius rc (angles from +y towards +x), the horns
  # (at +-90 deg) along y; shifted so that the bounding box is centred.
  rc, tm, lm = 0.016, 0.006, 0.0095
  moon = []
  for phi in np.deg2rad([-90.0, -45.0, 0.0, 45.0, 90.0]):
    moon.append((rc * np.sin(phi), rc * np.cos(phi), lm, tm, -phi))
  shift = 0.5 * ((rc + tm) - lm)
  moon = [(x, y - shift, hx, hy, yaw) for x, y, hx, hy, yaw in moon]
  return ((cube, np.pi / 2, False), (cylinder, np.pi / 4, False), (tri, np.pi, True),
          (star, np.pi / 2, False), (moon, np.pi, False))


FOOTPRINTS = _footprints()


def bounding_half(boxes) -> np.ndarray:
  """Half extents [2] of the bounding box (about the origin) of a footprint's boxes."""
  out = np.zeros(2)
  for x, y, hx, hy, yaw in boxes:
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey = abs(c) * hx + abs(s) * hy, abs(s) * hx + abs(c) * hy
    out = np.maximum(out, [abs(x) + ex, abs(y) + ey])
  return out


@base.register
class SortShape(base.Task):
  name = "sort_shape"
  kind = "unimanual"
  num_expert_steps = 6
  # With the scene's 3 Newton iterations (CPU MJX, 2026-12-18, seeds 0-9) 9 of 10 reached success,
  # 8 still had it at the last keyframe: one release diverged (a cube let go in its hole; the
  # keyframe undone, the episode failed), a star counted inside after its release was not after the
  # next keyframe, and a cube lying on the table moved 10 cm in a moon episode (causes not looked
  # into). With 8: 10/10, each still at the last keyframe, the other shapes still.
  scene_defaults = {"solver_iterations": 8}

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,              # see _arm_frame.acting_arm (None: the env's, else right)
        "shape_half_height": 0.016,
        "shape_density": 400.0,
        "slots": ((0.08, -0.2), (0.2, -0.2), (0.32, -0.2), (0.14, -0.085), (0.26, -0.085)),  # layout
        "jitter": 0.012,
        "sorter_x": (0.17, 0.23),        # layout frame: the middle hole's centre
        "sorter_y": (0.06, 0.09),
        "sorter_yaw": (-0.1, 0.1),
        "hole_half": 0.029,
        "hole_spacing": 0.075,
        "rim": 0.015,                    # top plate beyond the outer holes
        "sorter_height": 0.07,           # the top plate's top above the table
        "plate_half": 0.005,             # half thickness of the top plate
        "wall_half": 0.005,              # half thickness of the walls
        # expert
        "approach": 0.08,
        "grasp_below": 0.01,             # TCP below the shape's top when grasping
        "hover": 0.03,                   # the shape's bottom above the plate's top
        "insert": 0.006,                 # the shape's bottom below the plate's top when released
    }

  def instructions(self):
    return tuple(f"put the {s} in the shape sorter" for s in SHAPES)

  # ---------------------------------------------------------------------------------------------
  def sorter_half(self):
    """Outer half extents (x, y) of the sorter."""
    c = self.config
    return (2 * c["hole_spacing"] + c["hole_half"] + c["rim"], c["hole_half"] + c["rim"])

  def inner_half(self):
    """Half extents (x, y) of the sorter's inside (between the walls' inner faces)."""
    hx, hy = self.sorter_half()
    w = 2 * self.config["wall_half"]
    return (hx - w, hy - w)

  def assets(self):
    c = self.config
    h, ph, wh, hh, sp = c["sorter_height"], c["plate_half"], c["wall_half"], c["hole_half"], c["hole_spacing"]
    hz = c["shape_half_height"]
    largest = max(bounding_half(f[0]).max() for f in FOOTPRINTS)
    if not hh > largest + 0.003:
      raise ValueError(f"sort_shape: hole_half {hh} leaves < 3 mm round the largest shape ({largest:.4f})")
    if not sp > 2 * hh + 0.005:
      raise ValueError(f"sort_shape: hole_spacing {sp} leaves no tile between holes of half {hh}")
    if not h - 2 * ph > 2 * hz + 0.01:
      raise ValueError(f"sort_shape: sorter_height {h} leaves no room under the plate for a shape")
    sx, sy = self.sorter_half()
    zt = h - ph
    tiles = [(0.0, 0.5 * (sy + hh), sx, 0.5 * (sy - hh)), (0.0, -0.5 * (sy + hh), sx, 0.5 * (sy - hh))]
    edges = [-sx] + [(i - 2) * sp + s * hh for i in range(5) for s in (-1, 1)] + [sx]
    for lo, hi in zip(edges[0::2], edges[1::2]):       # the tiles between (and beyond) the holes
      tiles.append((0.5 * (lo + hi), 0.0, 0.5 * (hi - lo), hh))
    geoms = [f'<geom name="sorter_top{i}" class="furniture" type="box" pos="{x:.6g} {y:.6g} {zt:g}" '
             f'size="{hx:.6g} {hy:.6g} {ph:g}" mass="0.2" rgba="0.55 0.4 0.25 1"/>'
             for i, (x, y, hx, hy) in enumerate(tiles)]
    zw, hw = 0.5 * (h - 2 * ph), 0.5 * (h - 2 * ph)
    walls = [(0.0, sy - wh, sx, wh), (0.0, -(sy - wh), sx, wh),
             (sx - wh, 0.0, wh, sy - 2 * wh), (-(sx - wh), 0.0, wh, sy - 2 * wh)]
    geoms += [f'<geom name="sorter_wall{i}" class="furniture" type="box" pos="{x:.6g} {y:.6g} {zw:g}" '
              f'size="{hx:.6g} {hy:.6g} {hw:g}" mass="0.3" rgba="0.5 0.36 0.22 1"/>'
              for i, (x, y, hx, hy) in enumerate(walls)]
    body = f"""
    <body name="sorter" pos="0 0 {T}">
      {_arm_frame.placement_joints("sorter")}
      {"".join(geoms)}
    </body>"""
    for k, (name, (boxes, _, _)) in enumerate(zip(BODIES, FOOTPRINTS)):
      parts = "".join(
          f'<geom name="{name}_{i}" class="object" type="box" pos="{x:.6g} {y:.6g} 0" euler="0 0 {yaw:.6g}" '
          f'size="{hx:.6g} {hy:.6g} {hz:g}" density="{c["shape_density"]:g}" rgba="{RGBA[k]}"/>'
          for i, (x, y, hx, hy, yaw) in enumerate(boxes))
      body += f"""
    <body name="{name}" pos="{0.08 * k:g} -0.2 {T + hz:g}">
      <freejoint/>
      {parts}
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=BODIES)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._sorter = bound.body("sorter")
    self._sorter_placement = _arm_frame.placement_qpos(bound, "sorter")
    self._shape = jnp.array([bound.body(b) for b in BODIES])
    self._shape_qpos = [bound.free_qpos(b) for b in BODIES]
    self._shape_slot = jnp.array([bound.slot(b) for b in BODIES])
    self._period = jnp.array([f[1] for f in FOOTPRINTS])
    self._along_y = jnp.array([f[2] for f in FOOTPRINTS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 6)
    sorter = jnp.array([base.uniform(k[0], *c["sorter_x"]), base.uniform(k[1], *c["sorter_y"])])
    sorter_yaw = base.uniform(k[2], *c["sorter_yaw"])
    qpos = _arm_frame.set_placement(qpos, self._sorter_placement, f.xy(sorter), _arm_frame.wrap(f.yaw(sorter_yaw)))
    slots = jnp.asarray(c["slots"])[jax.random.permutation(k[3], len(BODIES))]
    jitter = base.uniform(k[4], -c["jitter"], c["jitter"], (len(BODIES), 2))
    yaw = base.uniform(k[5], -jnp.pi, jnp.pi, (len(BODIES),))
    for i, adr in enumerate(self._shape_qpos):
      qpos = qpos.at[adr:adr + 7].set(jnp.concatenate([
          f.xy(slots[i] + jitter[i]), jnp.array([T + c["shape_half_height"]]),
          base.yaw_quat(_arm_frame.wrap(f.yaw(yaw[i])))]))
    return qpos, {}

  def holes(self, data):
    """World xyz [5, 3] of the holes' centres at the top plate's top."""
    c = self.config
    rot = data.xmat[self._sorter].reshape(3, 3)
    local = jnp.stack([c["hole_spacing"] * (jnp.arange(5) - 2.0), jnp.zeros(5),
                       jnp.full(5, c["sorter_height"])], 1)
    return data.xpos[self._sorter] + local @ rot.T

  def inside(self, data) -> jax.Array:
    """bool [5]: each shape's origin is inside the sorter (held or not)."""
    c = self.config
    rot = data.xmat[self._sorter].reshape(3, 3)
    local = (data.xpos[self._shape] - data.xpos[self._sorter]) @ rot
    ix, iy = self.inner_half()
    below = local[:, 2] < c["sorter_height"] - 2 * c["plate_half"]
    return (jnp.abs(local[:, 0]) < ix) & (jnp.abs(local[:, 1]) < iy) & below & (local[:, 2] > -0.01)

  def success(self, data, info):
    v = info["variation"]
    held = jnp.any(info["held"] == self._shape_slot[v])
    return self.inside(data)[v] & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    v = info["variation"]
    natural = self.frame.yaw(_arm_frame.NATURAL_YAW)
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    tcp_quat = robot.mat_to_quat(tcp_rot)
    hand_yaw = _arm_frame.yaw_of(tcp_rot)
    body = self._shape[v]
    shape = data.xpos[body]
    shape_yaw = _arm_frame.yaw_of(data.xmat[body].reshape(3, 3))
    hz = c["shape_half_height"]
    # Grasp: the fingers (TCP y, (sin yaw, -cos yaw)) along the shape's x (TCP yaw = shape yaw +
    # pi/2) or y (TCP yaw = shape yaw); the equivalent yaw nearest the natural one.
    grasp_yaw = _arm_frame.closest_equivalent_yaw(
        shape_yaw + jnp.where(self._along_y[v], 0.0, jnp.pi / 2), natural, self._period[v])
    down = base.top_down_quat(grasp_yaw)
    grasp = shape + jnp.array([0.0, 0.0, hz - c["grasp_below"]])
    # Carry: turn the shape square with the sorter (period pi/2: the holes are square).
    sorter_yaw = _arm_frame.yaw_of(data.xmat[self._sorter].reshape(3, 3))
    square = _arm_frame.closest_equivalent_yaw(_arm_frame.wrap(sorter_yaw - shape_yaw), 0.0, jnp.pi / 2)
    turns = square + jnp.pi / 2 * jnp.arange(-2.0, 3.0)
    cost = jnp.abs(_arm_frame.wrap(hand_yaw + turns - natural))
    turn_hover = turns[jnp.argmin(cost)]
    turn = jnp.where(k <= 2, turn_hover, square)
    rot = _arm_frame.rotz(turn)
    in_hand = rot @ (tcp - shape)
    hole = self.holes(data)[v]
    hover = hole + jnp.array([0.0, 0.0, c["hover"] + hz]) + in_hand
    lowered = hole + jnp.array([0.0, 0.0, hz - c["insert"]]) + in_hand
    carried = robot.mat_to_quat(rot @ tcp_rot)
    up = jnp.array([0.0, 0.0, c["approach"]])

    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    pos = jnp.stack([grasp + up, grasp, hover, lowered, tcp, tcp + up])[kk]
    quat = jnp.stack([down, down, carried, carried, tcp_quat, tcp_quat])[kk]
    grip = jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 1.0])[kk]
    ignore = jnp.array([0.0, 1.0, 0.0, 1.0, 1.0, 1.0])[kk]
    return _arm_frame.arm_action(pos, quat, grip, ignore)
