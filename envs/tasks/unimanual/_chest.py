"""The chest of three drawers shared by open_drawer, put_in_drawer and (bimanual) put_item_in_drawer.

Chest frame: origin at the front face's bottom centre, x across, y into the chest. The carcass is one
solid box (`chest_carcass`, furniture). Each drawer `drawer_{name}` is a front plate (furniture) on a
slide joint `drawer_{name}_slide` along the chest's outward normal (-y), range [0, max_open], with a
vertical bar handle (`drawer_{name}_handle`, a graspable capsule body fixed to the drawer) on two
visual posts standing off the front. What is behind the front plate (the tray) is the task's: a
function of the drawer's name that returns its geoms, in the drawer frame (origin at the slot centre
on the front plate's inner face).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from envs.tasks.unimanual import _arm_frame

DRAWERS = ("top", "middle", "bottom")
LEVEL = {"bottom": 0, "middle": 1, "top": 2}   # slot from the floor up
HANDLES = tuple(f"drawer_{n}_handle" for n in DRAWERS)   # graspable bodies, in DRAWERS order
SLIDES = tuple(f"drawer_{n}_slide" for n in DRAWERS)     # slide joints, in DRAWERS order

HALF_WIDTH = 0.15
DEPTH = 0.24
PLINTH = 0.02          # height of the bottom rail below the lowest drawer
SLOT = 0.1             # height of one drawer slot
FRONT_HALF = (0.14, 0.006, 0.044)   # drawer front plate (x, y, z half extents)
HANDLE_RADIUS = 0.01
HANDLE_HALF_LENGTH = 0.026
STANDOFF = 0.035       # handle axis in front of the front plate's outer face

WOOD = 'rgba="0.55 0.38 0.25 1"'
FRONT_RGBA = 'rgba="0.72 0.55 0.38 1"'
METAL = 'rgba="0.75 0.75 0.8 1"'

# An open-topped tray behind a drawer's front plate (put_in_drawer, put_item_in_drawer), drawer frame.
TRAY_HALF_WIDTH = 0.13
TRAY_FLOOR_HALF = 0.004
TRAY_WALL_HALF = 0.004
TRAY_WALL_HEIGHT = 0.04                 # above the floor's top
TRAY_FLOOR_TOP = -FRONT_HALF[2] + 2 * TRAY_FLOOR_HALF


def slot_centre_z(level: int) -> float:
  return PLINTH + (level + 0.5) * SLOT


def chest_body(table_height: float, max_open: float, damping: float, tray: Callable[[str], str]) -> str:
  """MJCF of the `chest` body (on placement joints, see _arm_frame) with its three drawers."""
  fx, fy, fz = FRONT_HALF
  height = PLINTH + 3 * SLOT + 0.02
  hy = -(2 * fy + STANDOFF)                     # handle axis, drawer frame (front face at y=0)
  post_y, post_hy = hy / 2, -hy / 2 - 0.004
  drawers = []
  for name in DRAWERS:
    drawers.append(f"""
      <body name="drawer_{name}" pos="0 0 {slot_centre_z(LEVEL[name]):g}">
        <joint name="drawer_{name}_slide" type="slide" axis="0 -1 0" range="0 {max_open:g}"
               damping="{damping:g}" armature="0.05"/>
        <geom name="drawer_{name}_front" class="furniture" type="box" pos="0 {-fy:g} 0"
              size="{fx:g} {fy:g} {fz:g}" mass="0.3" {FRONT_RGBA}/>{tray(name)}
        <geom name="drawer_{name}_post_t" class="visual" type="box"
              pos="0 {post_y:g} {HANDLE_HALF_LENGTH:g}" size="0.006 {post_hy:g} 0.005" {METAL}/>
        <geom name="drawer_{name}_post_b" class="visual" type="box"
              pos="0 {post_y:g} {-HANDLE_HALF_LENGTH:g}" size="0.006 {post_hy:g} 0.005" {METAL}/>
        <body name="drawer_{name}_handle" pos="0 {hy:g} 0">
          <geom name="drawer_{name}_handle_geom" class="furniture" type="capsule"
                fromto="0 0 {-HANDLE_HALF_LENGTH:g} 0 0 {HANDLE_HALF_LENGTH:g}"
                size="{HANDLE_RADIUS:g}" mass="0.05" {METAL}/>
        </body>
      </body>""")
  return f"""
    <body name="chest" pos="0 0 {table_height}">
      {_arm_frame.placement_joints("chest")}
      <geom name="chest_carcass" class="furniture" type="box" pos="0 {DEPTH / 2 + 0.002:g} {height / 2:g}"
            size="{HALF_WIDTH:g} {DEPTH / 2:g} {height / 2:g}" mass="20" {WOOD}/>
      {"".join(drawers)}
    </body>"""


def tray_geoms(name: str, length: float) -> str:
  """MJCF of drawer `name`'s tray `length` deep (floor, two side walls, back wall; all colliding
  furniture, so an item lies in it), in the drawer frame (the `tray` argument of chest_body)."""
  tw, wh, wt, fh = TRAY_HALF_WIDTH, TRAY_WALL_HEIGHT, TRAY_WALL_HALF, TRAY_FLOOR_HALF
  wall_z = TRAY_FLOOR_TOP + wh / 2
  return f"""
        <geom name="drawer_{name}_floor" class="furniture" type="box" pos="0 {length / 2:g} {-FRONT_HALF[2] + fh:g}"
              size="{tw:g} {length / 2:g} {fh:g}" mass="0.1" {WOOD}/>
        <geom name="drawer_{name}_side_l" class="furniture" type="box" pos="{-tw + wt:g} {length / 2:g} {wall_z:g}"
              size="{wt:g} {length / 2:g} {wh / 2:g}" mass="0.05" {WOOD}/>
        <geom name="drawer_{name}_side_r" class="furniture" type="box" pos="{tw - wt:g} {length / 2:g} {wall_z:g}"
              size="{wt:g} {length / 2:g} {wh / 2:g}" mass="0.05" {WOOD}/>
        <geom name="drawer_{name}_back" class="furniture" type="box" pos="0 {length - wt:g} {wall_z:g}"
              size="{tw:g} {wt:g} {wh / 2:g}" mass="0.05" {WOOD}/>"""


def in_trays(data, drawer_bodies: jax.Array, pos: jax.Array, length: float) -> jax.Array:
  """bool [D]: the point `pos` (world xyz) inside each drawer's tray (`tray_geoms` of that `length`):
  between its walls, between its front plate and back wall, above its floor and below the walls' top,
  in the frames of the drawer bodies `drawer_bodies` [D]."""
  rot = data.xmat[drawer_bodies].reshape(-1, 3, 3)
  local = jnp.einsum("dji,dj->di", rot, pos[None] - data.xpos[drawer_bodies])
  inside_x = jnp.abs(local[:, 0]) <= TRAY_HALF_WIDTH - 2 * TRAY_WALL_HALF
  inside_y = (local[:, 1] >= 0.0) & (local[:, 1] <= length - 2 * TRAY_WALL_HALF)
  inside_z = (local[:, 2] >= TRAY_FLOOR_TOP) & (local[:, 2] <= TRAY_FLOOR_TOP + TRAY_WALL_HEIGHT)
  return inside_x & inside_y & inside_z
