"""`close_jar`: "close the {colour} jar" (RLBench close_jar). Unimanual.

Colours per episode, as in RLBench's 20-colour tasks: the jar the instruction names is drawn in the
variation's colour, the other in a random other one. The task lists the geoms it recolours
(`coloured_geoms`) and puts their rgba into its task state ("geom_rgba"); `Env.render_model` draws
them so (per env under vmap). MJX 3.17 has no box-cylinder collider, so jars and lid collide through
boxes and are drawn as cylinders.

Scene: two jars (fixtures on placement joints, see _arm_frame: a box collider, `jar_half`, drawn as a
cylinder) standing in a row on the far side of the table, and one lid (free, graspable: a flat box
collider, `lid_half`, wider than the jar's top, drawn as a flat cylinder) lying on the near side.
The lid is a free body; a "thread" is not simulated: screwing is turning the seated lid.

Placement: which jar stands in which of the two slots is random, both jitter in x and y; the lid
jitters in x, y and yaw.

Variations (20): the named jar's colour, COLOURS[v]; the other jar takes one of the 19 other colours
at random.

Success: the lid is seated on the named jar (the one of the instruction's colour: its centre within
`centre_tol` of the jar's axis, its bottom within `seat_tol` of the jar's top, level), it has been
turned clockwise (seen from above, the way a lid screws on) by at least `turn_threshold` rad while
seated on that jar, and no gripper holds it.
The turn is counted in the task state: after every keyframe, the change of the lid's yaw (wrapped;
a keyframe turns it by less than pi) is added while the lid was seated on the named jar before and
after the keyframe.

Expert (6 keyframes):
  0. above the lid (`approach`), gripper open, top-down, fingers across one pair of its faces, wrist
     yaw of the four equivalent ones chosen so that the turn to come stays inside joint 7's range;
  1. straight down (TCP at the lid's centre) and close: weld;
  2. carry it (lifted path) to `hover` above its seat on the named jar;
  3. straight down: the lid's bottom `press` below the jar's top (pressed on while turned);
  4. turn the hand about the vertical through the lid's centre by -`turn_to` (clockwise);
  5. open: released, the lid rests on the jar.
For an instruction whose colour no jar has (the expert of another episode's instruction), it holds
still.

Measured (MJX on CPU, 2026-12-18, 8 episodes of 8 variations): success in 8/8 after keyframe 5,
turned 1.47-1.50 rad, deepest overlap of two geoms 1.2 mm. benchmarks/task_success has not been run
on it yet (20 variations x 32 seeds).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import controller as controller_lib
from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

T = scene_lib.TABLE_HEIGHT
# RLBench's 20 variation colours (names and RGB).
PALETTE = (("red", (1.0, 0.0, 0.0)), ("maroon", (0.5, 0.0, 0.0)), ("lime", (0.0, 1.0, 0.0)),
           ("green", (0.0, 0.5, 0.0)), ("blue", (0.0, 0.0, 1.0)), ("navy", (0.0, 0.0, 0.5)),
           ("yellow", (1.0, 1.0, 0.0)), ("cyan", (0.0, 1.0, 1.0)), ("magenta", (1.0, 0.0, 1.0)),
           ("silver", (0.75, 0.75, 0.75)), ("gray", (0.5, 0.5, 0.5)), ("orange", (1.0, 0.5, 0.0)),
           ("olive", (0.5, 0.5, 0.0)), ("purple", (0.5, 0.0, 0.5)), ("teal", (0.0, 0.5, 0.5)),
           ("azure", (0.0, 0.5, 1.0)), ("violet", (0.5, 0.0, 1.0)), ("rose", (1.0, 0.0, 0.5)),
           ("black", (0.0, 0.0, 0.0)), ("white", (1.0, 1.0, 1.0)))
COLOURS = tuple(name for name, _ in PALETTE)
_RGBA = np.array([(*rgb, 1.0) for _, rgb in PALETTE], np.float32)
JARS = ("jar_a", "jar_b")


@base.register
class CloseJar(base.Task):
  name = "close_jar"
  kind = "unimanual"
  num_expert_steps = 6

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,            # see _arm_frame.acting_arm (None: the env's, else right)
        "jar_half": (0.026, 0.045),    # collider half width, half height
        "lid_half": (0.032, 0.01),     # wider than the jar (the fingers open to 0.08 m)
        "slot_x": (0.06, 0.3),         # layout frame: the two jars' slots
        "jar_y": (0.04, 0.1),
        "jar_jitter": 0.02,
        "lid_x": (0.14, 0.26),
        "lid_y": (-0.2, -0.14),
        "lid_yaw": (-0.6, 0.6),
        "centre_tol": 0.012,
        "seat_tol": 0.006,
        "turn_threshold": 1.2,         # rad, clockwise while seated
        # expert
        "approach": 0.08,
        "hover": 0.04,
        "press": 0.002,
        "turn_to": 1.5,
        "wrist_margin": 0.75,          # grasp yaw this far counter-clockwise of the natural one
    }

  def instructions(self):
    return tuple(f"close the {c} jar" for c in COLOURS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    (jw, jh), (lw, lh) = c["jar_half"], c["lid_half"]
    if not lw > jw:
      raise ValueError(f"close_jar: lid_half[0] must exceed jar_half[0], got {lw}, {jw}")
    jars = "".join(f"""
    <body name="{j}" pos="0 0 {T}">
      {_arm_frame.placement_joints(j)}
      <geom name="{j}_collider" class="furniture" type="box" pos="0 0 {jh:g}" size="{jw:g} {jw:g} {jh:g}"
            mass="0.5" rgba="1 1 1 0"/>
      <geom name="{j}_geom" class="visual" type="cylinder" pos="0 0 {jh:g}" size="{jw * 1.1:g} {jh:g}"
            rgba="0.8 0.8 0.8 1"/>
    </body>""" for j in JARS)
    lid = f"""
    <body name="lid" pos="0.2 -0.15 {T + lh:g}">
      <freejoint/>
      <geom name="lid_collider" class="object" type="box" size="{lw:g} {lw:g} {lh:g}" density="400"
            rgba="1 1 1 0"/>
      <geom name="lid_geom" class="visual" type="cylinder" size="{lw * 1.05:g} {lh:g}"
            rgba="0.55 0.55 0.58 1"/>
    </body>"""
    return scene_lib.TaskAssets(worldbody=jars + lid, graspable=("lid",))

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._jar = jnp.array([bound.body(j) for j in JARS])
    self._jar_placement = [_arm_frame.placement_qpos(bound, j) for j in JARS]
    self.coloured_geoms = jnp.array([bound.geom(f"{j}_geom") for j in JARS])
    self._lid = bound.body("lid")
    self._lid_qpos = bound.free_qpos("lid")
    self._lid_slot = bound.slot("lid")
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 8)
    named = jax.random.randint(k[0], (), 0, 2)              # which jar is the named one
    other = (variation + jax.random.randint(k[1], (), 1, len(COLOURS))) % len(COLOURS)
    colour = jnp.where(jnp.arange(2) == named, variation, other)
    slots = jnp.asarray(c["slot_x"])[jax.random.permutation(k[2], 2)]
    jitter = base.uniform(k[3], -c["jar_jitter"], c["jar_jitter"], (2, 2))
    row = base.uniform(k[4], *c["jar_y"])
    for i, adr in enumerate(self._jar_placement):
      xy = jnp.stack([slots[i], row]) + jitter[i]
      qpos = _arm_frame.set_placement(qpos, adr, f.xy(xy), _arm_frame.wrap(f.yaw(0.0)))
    lid = jnp.array([base.uniform(k[5], *c["lid_x"]), base.uniform(k[6], *c["lid_y"])])
    lid_yaw = f.yaw(base.uniform(k[7], *c["lid_yaw"]))
    qpos = qpos.at[self._lid_qpos:self._lid_qpos + 7].set(jnp.concatenate([
        f.xy(lid), jnp.array([T + c["lid_half"][1]]), base.yaw_quat(lid_yaw)]))
    state = {"colour": colour, "geom_rgba": jnp.asarray(_RGBA)[colour],
             "turned": jnp.zeros(()), "last_yaw": lid_yaw, "was_seated": jnp.zeros((), bool)}
    return qpos, state

  @staticmethod
  def jar_of_colour(task_state, colour) -> tuple[jax.Array, jax.Array]:
    """(index of the jar of that colour, whether there is one)."""
    match = task_state["colour"] == colour
    return jnp.argmax(match), jnp.any(match)

  def seated(self, data, jar_index) -> jax.Array:
    """The lid sits on that jar (held or not)."""
    c = self.config
    (_, jh), (_, lh) = c["jar_half"], c["lid_half"]
    jar = data.xpos[self._jar[jar_index]]
    lid = data.xpos[self._lid]
    centred = jnp.linalg.norm(lid[:2] - jar[:2]) <= c["centre_tol"]
    bottom = lid[2] - lh - (jar[2] + 2 * jh)
    level = data.xmat[self._lid].reshape(3, 3)[2, 2] > 0.98
    return centred & (jnp.abs(bottom) <= c["seat_tol"]) & level

  def update(self, data, info):
    s = info["task"]
    yaw = _arm_frame.yaw_of(data.xmat[self._lid].reshape(3, 3))
    now = self.seated(data, self.jar_of_colour(s, info["variation"])[0])
    delta = _arm_frame.wrap(yaw - s["last_yaw"])
    turned = s["turned"] + jnp.where(now & s["was_seated"], -delta, 0.0)    # clockwise positive
    return {**s, "turned": turned, "last_yaw": yaw, "was_seated": now}

  def success(self, data, info):
    s = info["task"]
    held = jnp.any(info["held"] == self._lid_slot)
    return self.seated(data, self.jar_of_colour(s, info["variation"])[0]) & (s["turned"] >= self.config["turn_threshold"]) & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    (_, jh), (_, lh) = c["jar_half"], c["lid_half"]
    lid = data.xpos[self._lid]
    lid_yaw = _arm_frame.yaw_of(data.xmat[self._lid].reshape(3, 3))
    # The lid is square: four grasp yaws; the one nearest "natural + margin" leaves the clockwise
    # turn (joint 7 turns the other way, one to one) inside the wrist's range.
    reference = self.frame.yaw(_arm_frame.NATURAL_YAW) + c["wrist_margin"]
    grasp_yaw = _arm_frame.closest_equivalent_yaw(lid_yaw, reference, jnp.pi / 2)
    down = base.top_down_quat(grasp_yaw)
    target, present = self.jar_of_colour(info["task"], info["variation"])
    jar = data.xpos[self._jar[target]]
    tcp = data.site_xpos[self._tcp]
    tcp_rot = data.site_xmat[self._tcp].reshape(3, 3)
    # Seat: the lid's centre over the jar's axis, its bottom `press` into the top; the hand's target
    # follows from where the lid sits in the hand now.
    seat = jnp.concatenate([jar[:2], jnp.array([jar[2] + 2 * jh + lh - c["press"]])])
    carry = seat + jnp.array([0.0, 0.0, c["hover"]]) + (tcp - lid)
    press = seat + (tcp - lid)
    turn = _arm_frame.rotz(-c["turn_to"])
    turned_pos = lid + turn @ (tcp - lid)
    kk = jnp.clip(k, 0, self.num_expert_steps - 1)
    pos = jnp.select([kk == 0, kk == 1, kk == 2, kk == 3, kk == 4],
                     [lid + jnp.array([0.0, 0.0, c["approach"]]), lid, carry, press, turned_pos], tcp)
    quat = jnp.select([kk <= 1, kk == 4], [down, robot.mat_to_quat(turn @ tcp_rot)],
                      robot.mat_to_quat(tcp_rot))
    grip = jnp.where((kk == 0) | (kk == 5), 1.0, 0.0)
    ignore = jnp.where((kk == 0) | (kk == 2), 0.0, 1.0)
    # No jar of the instruction's colour (an expert run on another episode's instruction): hold still.
    pos = jnp.where(present, pos, tcp)
    quat = jnp.where(present, quat, robot.mat_to_quat(tcp_rot))
    grip = jnp.where(present, grip, 1.0)
    return controller_lib.make_action(jnp.stack([pos, pos]), jnp.stack([quat, quat]),
                                      jnp.full(2, grip), jnp.full(2, ignore))
