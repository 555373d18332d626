"""`pick_laptop` (RLBench2 bimanual_pick_laptop): "pick up the notebook". A long-horizon task.

A closed laptop lies on the table: a base box (`base_half_size`) and a lid box (`lid_half_size`, the
same footprint) on top of it, the lid a child body on a hinge along the base's far (+y) top edge. The
hinge is limited to [0, `lid_max_angle`] (0 = closed) with a little stiffness and damping towards
closed, so gravity and the spring keep the lid shut while the laptop is pressed, tilted and carried
(lid and base, parent and child, do not collide: the joint limit is what keeps the lid on the base).
Under the base's centre is a riser (`foot_half_size`, a box of the base body, like pick_plate's foot),
so the laptop's edges are 1.6 cm above the table: too low for a finger to get under (the left hand's
pinch on the untilted laptop would put its lower finger ~5 mm into the table; with a 2.2 cm riser it
cleared the table by 0.7 mm, so the riser is lower than the plate's foot), and the laptop is too wide
(0.24 x 0.18 m) to take from above. Pressed down, it tips ~18 degrees over the riser's near edge.

The expert is pick_plate's (this class subclasses `PickPlate` and changes only the assets, the slab's
dimensions and the success height): the RIGHT arm presses the laptop's near (-y) edge down so that it
tips over the riser's edge and its far (hinge) edge rises; the LEFT arm pinches the raised far edge
(one finger on the lid, one under the base), the right arm lets go and the left arm lifts it by
`lift` (0.26 m: the left arm reaches it, the laptop ends ~0.29 m above the table; see
envs/tasks/bimanual/pick_plate.py for the keyframes). The right hand presses 3 mm below the tilted
laptop's top (`press_z`), on the lid, which the press pushes closed: the stiff joint limit
(`solreflimit` 0.01 s) lets it sag ~0.004 rad (pressed, 2026-12-17, CPU; 0.06 rad with the default
limit softness and a deeper press).

Success: the base's centre is at least `lift_height` above the table top (REFERENCE: "laptop lid/body
raised above a height (z >= table + 0.25)": `lift_height` 0.25, where pick_plate has 0.15) and a
gripper holds the laptop (info["held"] has its slot for either arm), as pick_plate: a laptop flung
up, or falling, by other contacts is not picked up.
"""
from __future__ import annotations

from envs import scene as scene_lib
from envs.tasks import base
from envs.tasks.bimanual.pick_plate import PickPlate

T = scene_lib.TABLE_HEIGHT


@base.register
class PickLaptop(PickPlate):
  name = "pick_laptop"
  slab_body = "laptop"

  @classmethod
  def default_config(cls):
    c = super().default_config()
    del c["plate_half_size"]
    c.update({
        "base_half_size": (0.12, 0.09, 0.007),
        "lid_half_size": (0.12, 0.09, 0.004),
        "foot_half_size": (0.035, 0.04, 0.008),
        "press_z": 0.027,           # TCP height above the table while pressing: ~3 mm below the
                                    # tilted laptop's top at the press point
        "lid_max_angle": 1.8,       # hinge range [0, lid_max_angle] (rad), 0 = closed
        "lid_stiffness": 0.3,       # N m / rad towards closed (springref 0)
        "lid_damping": 0.05,
        "lift_height": 0.25,
        "lift": 0.26,
    })
    return c

  def instructions(self):
    return ("pick up the notebook",)

  def slab_half_size(self):
    """The closed laptop: base and lid stacked, centred on the body origin."""
    bx, by, bz = self.config["base_half_size"]
    return (bx, by, bz + self.config["lid_half_size"][2])

  def rest_height(self):
    return T + 2 * self.config["foot_half_size"][2] + self.slab_half_size()[2]

  def assets(self):
    c = self.config
    bx, by, bz = c["base_half_size"]
    lx, ly, lz = c["lid_half_size"]
    fx, fy, fz = c["foot_half_size"]
    hz = bz + lz
    body = f"""
    <body name="laptop" pos="0.23 0 {self.rest_height()}">
      <freejoint/>
      <geom name="laptop_base" class="object" type="box" size="{bx} {by} {bz}" pos="0 0 {bz - hz}"
            rgba="0.35 0.36 0.4 1"/>
      <geom name="laptop_foot" class="object" type="box" size="{fx} {fy} {fz}" pos="0 0 {-hz - fz}"
            rgba="0.2 0.2 0.22 1"/>
      <body name="laptop_lid" pos="0 {by} {2 * bz - hz}">
        <joint name="laptop_hinge" type="hinge" axis="-1 0 0" limited="true"
               range="0 {c['lid_max_angle']}" stiffness="{c['lid_stiffness']}" springref="0"
               damping="{c['lid_damping']}" armature="0.001"
               solreflimit="0.01 1" solimplimit="0.95 0.99 0.001"/>
        <geom name="laptop_lid" class="object" type="box" size="{lx} {ly} {lz}" pos="0 {-ly} {lz}"
              rgba="0.55 0.56 0.6 1"/>
      </body>
    </body>"""
    return scene_lib.TaskAssets(worldbody=body, graspable=("laptop",),
                                grasp_margins=(c["grasp_margin"],))
