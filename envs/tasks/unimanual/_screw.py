"""Screwing an object onto a seat by turning it (close_jar's lid, screw_bulb's bulb): helpers shared by
those tasks (no task here).

No thread is simulated: the object is a free body that rests on a fixed seat; "screwed" means it has
been turned clockwise (seen from above) by enough while seated there. The turn is counted in the task
state: after every keyframe, the change of the object's yaw (wrapped: a keyframe turns it by less than
pi) is added while the object was seated before and after the keyframe.

The expert (6 keyframes):
  0. `approach` above the grasp point, gripper open, top-down at the given yaw;
  1. straight down to the grasp point and close: weld;
  2. carry it (lifted path) to `hover` above its seat;
  3. straight down: the object's bottom `press` below the seat (pressed on while turned);
  4. turn the hand about the vertical through the object's origin by -`turn_to` (clockwise);
  5. open: released, the object rests on the seat.
The carry and press targets follow from where the object sits in the hand now.
"""
from __future__ import annotations

import jax.numpy as jnp

from envs import robot
from envs.tasks import base
from envs.tasks.unimanual import _arm_frame

NUM_EXPERT_STEPS = 6

# Config keys of every screwing task: the seated and turned checks, and the expert's.
DEFAULTS = {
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


def seated(data, body, bottom, seat, centre_tol, seat_tol):
  """Body `body` stands on the seat: its origin within `centre_tol` of the vertical through `seat`
  (world xyz of the seat's top centre), its bottom (`bottom` below its origin) within `seat_tol` of
  the seat's height, and upright."""
  pos = data.xpos[body]
  centred = jnp.linalg.norm(pos[:2] - seat[:2]) <= centre_tol
  gap = pos[2] - bottom - seat[2]
  upright = data.xmat[body].reshape(3, 3)[2, 2] > 0.98
  return centred & (jnp.abs(gap) <= seat_tol) & upright


def initial_turn_state(yaw):
  return {"turned": jnp.zeros(()), "last_yaw": yaw, "was_seated": jnp.zeros((), bool)}


def count_turn(state, data, body, seated_now):
  """The task state with this keyframe's clockwise turn of `body` added (if seated before and now)."""
  yaw = _arm_frame.yaw_of(data.xmat[body].reshape(3, 3))
  delta = _arm_frame.wrap(yaw - state["last_yaw"])
  turned = state["turned"] + jnp.where(seated_now & state["was_seated"], -delta, 0.0)
  return {**state, "turned": turned, "last_yaw": yaw, "was_seated": seated_now}


def expert_action(data, k, *, tcp_site, obj, grasp, grasp_yaw, seat, bottom, present, approach,
                  hover, press, turn_to):
  """The k-th keyframe (see the module docstring). obj: world position of the object's origin;
  grasp: where the TCP grasps it; seat: world xyz of the seat's top centre; bottom: how far the
  object's bottom is below its origin; present: False -> hold still (there is no such object: the
  expert of another episode's instruction)."""
  tcp = data.site_xpos[tcp_site]
  tcp_rot = data.site_xmat[tcp_site].reshape(3, 3)
  hold = robot.mat_to_quat(tcp_rot)
  pressed = seat + jnp.array([0.0, 0.0, bottom - press])   # the object's origin, pressed on
  carry = pressed + jnp.array([0.0, 0.0, hover]) + (tcp - obj)
  turn = _arm_frame.rotz(-turn_to)
  turned_pos = obj + turn @ (tcp - obj)
  kk = jnp.clip(k, 0, NUM_EXPERT_STEPS - 1)
  pos = jnp.select([kk == 0, kk == 1, kk == 2, kk == 3, kk == 4],
                   [grasp + jnp.array([0.0, 0.0, approach]), grasp, carry, pressed + (tcp - obj),
                    turned_pos], tcp)
  quat = jnp.select([kk <= 1, kk == 4], [base.top_down_quat(grasp_yaw), robot.mat_to_quat(turn @ tcp_rot)],
                    hold)
  grip = jnp.where((kk == 0) | (kk == 5), 1.0, 0.0)
  ignore = jnp.where((kk == 0) | (kk == 2), 0.0, 1.0)
  pos, quat, grip = _arm_frame.hold_still_unless(present, pos, quat, grip, tcp, hold)
  return _arm_frame.arm_action(pos, quat, grip, ignore)

