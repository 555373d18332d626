"""`screw_bulb`: "screw in the {colour} light bulb" (RLBench light_bulb_in). Unimanual.

Colours per episode, as in RLBench's 20-colour tasks (_colours): the bulb the instruction names has
glass of the variation's colour, the other bulb glass of a random other one.

Scene: two bulb holders (fixtures on placement joints, see _arm_frame: low square pedestals) on the
near side of the table, a bulb standing on each, and a lamp (a fixture: a square base plate and a
column, `socket_half`, drawn as a cylinder, whose top is the socket) on the far side. A bulb is a free,
graspable body of two primitives: a heavy square screw base (`base_half`, its origin at the base's
centre) and a light glass sphere (`glass_radius`) above it. No thread is simulated: screwing is turning
the seated bulb (see _screw).

Placement: which bulb stands on which of the two holder slots is random; holders and lamp jitter in
x and y; each bulb's yaw is random.

Variations (20): the named bulb's colour, COLOURS[v]; the other bulb takes one of the 19 other
colours at random.

Success: the named bulb (the one of the instruction's colour) is seated in the socket (its axis within
`centre_tol` of the socket's, its base's bottom within `seat_tol` of the socket's top, upright), it has
been turned clockwise by at least `turn_threshold` rad while seated there, and no gripper holds it.

Expert: _screw's 6 keyframes, grasping the named bulb by its glass (TCP at the sphere's centre), top-
down at the wrist yaw that leaves the turn to come inside joint 7's range (the sphere grasps alike at
any yaw); it seats the bulb in the socket. For an instruction whose colour no bulb has (the expert of
another episode's instruction), it holds still.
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
BULBS = ("bulb_a", "bulb_b")
HOLDERS = ("holder_a", "holder_b")


@base.register
class ScrewBulb(base.Task):
  name = "screw_bulb"
  kind = "unimanual"
  num_expert_steps = _screw.NUM_EXPERT_STEPS

  @classmethod
  def default_config(cls):
    return {
        "acting_arm": None,             # see _arm_frame.acting_arm (None: the env's, else right)
        "base_half": (0.014, 0.014),    # screw base: half width, half height
        "glass_radius": 0.022,
        "glass_lift": 0.018,            # the sphere's centre above the base's top
        "holder_half": (0.03, 0.01),    # pedestal: half width, half height
        "socket_half": (0.022, 0.04),   # lamp column: half width, half height (its top: the socket)
        "lamp_base_half": (0.05, 0.006),
        "slot_x": (0.1, 0.26),          # layout frame: the two holders' slots
        "holder_y": (-0.2, -0.14),
        "holder_jitter": 0.015,
        "lamp_x": (0.14, 0.22),
        "lamp_y": (0.04, 0.1),
        **_screw.DEFAULTS,
        "centre_tol": 0.01,             # tighter than the jar's: the socket is narrower than a jar
    }

  def instructions(self):
    return tuple(f"screw in the {c} light bulb" for c in COLOURS)

  # ---------------------------------------------------------------------------------------------
  def assets(self):
    c = self.config
    (bw, bh), r, lift = c["base_half"], c["glass_radius"], c["glass_lift"]
    (hw, hh), (sw, sh), (pw, ph) = c["holder_half"], c["socket_half"], c["lamp_base_half"]
    if not r > bw:
      raise ValueError(f"screw_bulb: glass_radius must exceed base_half[0], got {r}, {bw}")
    holders = "".join(f"""
    <body name="{h}" pos="0 0 {T}">
      {_arm_frame.placement_joints(h)}
      <geom name="{h}_geom" class="furniture" type="box" pos="0 0 {hh:g}" size="{hw:g} {hw:g} {hh:g}"
            mass="0.5" rgba="0.35 0.3 0.25 1"/>
    </body>""" for h in HOLDERS)
    lamp = f"""
    <body name="lamp" pos="0 0 {T}">
      {_arm_frame.placement_joints("lamp")}
      <geom name="lamp_plate" class="furniture" type="box" pos="0 0 {ph:g}" size="{pw:g} {pw:g} {ph:g}"
            mass="1" rgba="0.2 0.2 0.22 1"/>
      <geom name="lamp_collider" class="furniture" type="box" pos="0 0 {sh:g}" size="{sw:g} {sw:g} {sh:g}"
            mass="0.5" rgba="1 1 1 0"/>
      <geom name="lamp_geom" class="visual" type="cylinder" pos="0 0 {sh:g}" size="{sw * 1.1:g} {sh:g}"
            rgba="0.25 0.25 0.28 1"/>
    </body>"""
    bulbs = "".join(f"""
    <body name="{b}" pos="{0.1 + 0.1 * i:g} -0.17 {T + 2 * hh + bh:g}">
      <freejoint/>
      <geom name="{b}_base" class="object" type="box" size="{bw:g} {bw:g} {bh:g}" density="3000"
            rgba="0.7 0.65 0.5 1"/>
      <geom name="{b}_glass" class="object" type="sphere" pos="0 0 {bh + lift:g}" size="{r:g}"
            density="150" rgba="0.9 0.9 0.9 1"/>
    </body>""" for i, b in enumerate(BULBS))
    return scene_lib.TaskAssets(worldbody=holders + lamp + bulbs, graspable=BULBS)

  def bind(self, bound):
    super().bind(bound)
    self.frame = _arm_frame.arm_frame(self, bound)
    self._holder_placement = [_arm_frame.placement_qpos(bound, h) for h in HOLDERS]
    self._lamp = bound.body("lamp")
    self._lamp_placement = _arm_frame.placement_qpos(bound, "lamp")
    self._bulb = jnp.array([bound.body(b) for b in BULBS])
    self._bulb_qpos = [bound.free_qpos(b) for b in BULBS]
    self._bulb_slot = jnp.array([bound.slot(b) for b in BULBS])
    self.coloured_geoms = jnp.array([bound.geom(f"{b}_glass") for b in BULBS])
    self._tcp = int(bound.index.tcp_site[robot.ARMS.index(self.frame.arm)])

  # ---------------------------------------------------------------------------------------------
  def initialize(self, rng, qpos, variation):
    c = self.config
    f = self.frame
    k = jax.random.split(rng, 7)
    colour = _colours.named_and_other(k[0], variation)
    slots = jnp.asarray(c["slot_x"])[jax.random.permutation(k[1], 2)]
    jitter = base.uniform(k[2], -c["holder_jitter"], c["holder_jitter"], (2, 2))
    row = base.uniform(k[3], *c["holder_y"])
    bulb_yaw = base.uniform(k[4], -jnp.pi, jnp.pi, (2,))
    bulb_z = T + 2 * c["holder_half"][1] + c["base_half"][1]
    for i, adr in enumerate(self._holder_placement):
      xy = f.xy(jnp.stack([slots[i], row]) + jitter[i])
      qpos = _arm_frame.set_placement(qpos, adr, xy, _arm_frame.wrap(f.yaw(0.0)))
      qpos = qpos.at[self._bulb_qpos[i]:self._bulb_qpos[i] + 7].set(jnp.concatenate([
          xy, jnp.array([bulb_z]), base.yaw_quat(bulb_yaw[i])]))
    lamp = jnp.array([base.uniform(k[5], *c["lamp_x"]), base.uniform(k[6], *c["lamp_y"])])
    qpos = _arm_frame.set_placement(qpos, self._lamp_placement, f.xy(lamp), _arm_frame.wrap(f.yaw(0.0)))
    # Turns are counted for the named bulb only.
    named = _colours.index_of_colour(colour, variation)[0]
    state = {"colour": colour, "geom_rgba": jnp.asarray(_colours.RGBA)[colour],
             **_screw.initial_turn_state(bulb_yaw[named])}
    return qpos, state

  def socket(self, data):
    """World xyz of the socket's top centre."""
    return data.xpos[self._lamp] + jnp.array([0.0, 0.0, 2 * self.config["socket_half"][1]])

  def named_bulb(self, info):
    """(index of the bulb of the instruction's colour, whether there is one)."""
    return _colours.index_of_colour(info["task"]["colour"], info["variation"])

  def seated(self, data, bulb_index) -> jax.Array:
    """That bulb sits in the socket (held or not)."""
    c = self.config
    return _screw.seated(data, self._bulb[bulb_index], c["base_half"][1], self.socket(data),
                         c["centre_tol"], c["seat_tol"])

  def update(self, data, info):
    named = self.named_bulb(info)[0]
    return _screw.count_turn(info["task"], data, self._bulb[named], self.seated(data, named))

  def success(self, data, info):
    named = self.named_bulb(info)[0]
    held = jnp.any(info["held"] == self._bulb_slot[named])
    turned = info["task"]["turned"] >= self.config["turn_threshold"]
    return self.seated(data, named) & turned & ~held

  # ---------------------------------------------------------------------------------------------
  def expert_action(self, data, info, k):
    c = self.config
    named, present = self.named_bulb(info)
    bulb = data.xpos[self._bulb[named]]
    glass = bulb + data.xmat[self._bulb[named]].reshape(3, 3) @ jnp.array(
        [0.0, 0.0, c["base_half"][1] + c["glass_lift"]])
    grasp_yaw = self.frame.yaw(_arm_frame.NATURAL_YAW) + c["wrist_margin"]
    return _screw.expert_action(
        data, k, tcp_site=self._tcp, obj=bulb, grasp=glass, grasp_yaw=grasp_yaw,
        seat=self.socket(data), bottom=c["base_half"][1], present=present,
        approach=c["approach"], hover=c["hover"], press=c["press"], turn_to=c["turn_to"])
