"""`close_jar`: "close the {colour} jar" (RLBench close_jar). Unimanual.

Colours per episode, as in RLBench's 20-colour tasks (_colours): the jar the instruction names is
drawn in the variation's colour, the other in a random other one. MJX 3.17 has no box-cylinder
collider, so jars and lid collide through boxes and are drawn as cylinders.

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
turned clockwise by at least `turn_threshold` rad while seated on that jar (counted as in _screw),
and no gripper holds it.

Expert: _screw's 6 keyframes, grasping the lid at its centre, top-down, fingers across one pair of
its faces, at the one of the four equivalent wrist yaws that leaves the turn to come inside joint 7's
range; it seats the lid on the named jar. For an instruction whose colour no jar has (the expert of
another episode's instruction), it holds still.

Measured (MJX on CPU, 2026-12-18, 8 episodes of 8 variations): success in 8/8 after keyframe 5,
turned 1.47-1.50 rad, deepest overlap of two geoms 1.2 mm. benchmarks/task_success has not been run
on it yet (20 variations x 32 seeds).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import robot
from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame
from envs.tasks.unimanual import _colours
from envs.tasks.unimanual import _screw

T = scene_lib.TABLE_HEIGHT
COLOURS = _colours.COLOURS
JARS = ("jar_a", "jar_b")


@base.register
class CloseJar(base.Task):
  name = "close_jar"
  kind = "unimanual"
  num_expert_steps = _screw.NUM_EXPERT_STEPS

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
        **_screw.DEFAULTS,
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
    k = jax.random.split(rng, 7)
    colour = _colours.named_and_other(k[0], variation)
    slots = jnp.asarray(c["slot_x"])[jax.random.permutation(k[1], 2)]
    jitter = base.uniform(k[2], -c["jar_jitter"], c["jar_jitter"], (2, 2))
    row = base.uniform(k[3], *c["jar_y"])
    for i, adr in enumerate(self._jar_placement):
      xy = jnp.stack([slots[i], row]) + jitter[i]
      qpos = _arm_frame.set_placement(qpos, adr, f.xy(xy), _arm_frame.wrap(f.yaw(0.0)))
    lid = jnp.array([base.uniform(k[4], *c["lid_x"]), base.uniform(k[5], *c["lid_y"])])
    lid_yaw = f.yaw(base.uniform(k[6], *c["lid_yaw"]))
    qpos = qpos.at[self._lid_qpos:self._lid_qpos + 7].set(jnp.concatenate([
        f.xy(lid), jnp.array([T + c["lid_half"][1]]), base.yaw_quat(lid_yaw)]))
    state = {"colour": colour, "geom_rgba": jnp.asarray(_colours.RGBA)[colour],
             **_screw.initial_turn_state(lid_yaw)}
    return qpos, state

  def jar_top(self, data, jar_index):
    return data.xpos[self._jar[jar_index]] + jnp.array([0.0, 0.0, 2 * self.config["jar_half"][1]])

  def seated(self, data, jar_index) -> jax.Array:
    """The lid sits on that jar (held or not)."""
    c = self.config
    return _screw.seated(data, self._lid, c["lid_half"][1], self.jar_top(data, jar_index),
                         c["centre_tol"], c["seat_tol"])

  def named_jar(self, info):
    """(index of the jar of the instruction's colour, whether there is one)."""
    return _colours.index_of_colour(info["task"]["colour"], info["variation"])

  def update(self, data, info):
    return _screw.count_turn(info["task"], data, self._lid, self.seated(data, self.named_jar(info)[0]))

  def success(self, data, info):
    held = jnp.any(info["held"] == self._lid_slot)
    turned = info["task"]["turned"] >= self.config["turn_threshold"]
    return self.seated(data, self.named_jar(info)[0]) & turned & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    lid = data.xpos[self._lid]
    lid_yaw = _arm_frame.yaw_of(data.xmat[self._lid].reshape(3, 3))
    # The lid is square: four grasp yaws; the one nearest "natural + margin" leaves the clockwise
    # turn (joint 7 turns the other way, one to one) inside the wrist's range.
    reference = self.frame.yaw(_arm_frame.NATURAL_YAW) + c["wrist_margin"]
    grasp_yaw = _arm_frame.closest_equivalent_yaw(lid_yaw, reference, jnp.pi / 2)
    target, present = self.named_jar(info)
    return _screw.expert_action(
        data, k, tcp_site=self._tcp, obj=lid, grasp=lid, grasp_yaw=grasp_yaw,
        seat=self.jar_top(data, target), bottom=c["lid_half"][1], present=present,
        approach=c["approach"], hover=c["hover"], press=c["press"], turn_to=c["turn_to"])
