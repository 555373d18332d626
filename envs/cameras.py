"""Batched ray-cast RGB-D cameras for MJX scenes.

The cameras are the MJCF ``<camera>`` elements of the scene, looked up by name. A renderer is built once
from the ``mujoco.MjModel`` (static information: camera ids, geom types and groups) and then called as a
pure function of ``(mjx.Model, mjx.Data)``; it is jit-able and vmap-able over envs (vmap the Data, share
the Model, or vmap both when per-env colours/sizes differ).

Conventions:

* Camera frame as in MuJoCo: the camera looks along ``-z`` of ``data.cam_xmat``, ``+y`` is image up and
  ``+x`` image right; ``model.cam_fovy`` is the vertical field of view (degrees); square pixels; rays go
  through pixel centres; row 0 is the top row of the image.
* ``depth`` is z-depth along the optical axis (metres), **0 where the ray hits nothing** (``valid`` is
  False there, ``points`` are 0, ``rgb`` is the background colour, ``geom_id`` is -1).
* ``rgb`` is float32 in 0..255: the geom's rgba (its material's rgba when it has one) times a Lambert
  term ``ambient + diffuse * max(0, n . l)`` with a fixed directional light; textures are ignored.
* Visible geoms: those in the enabled ``geomgroup`` s (default groups 0, 1, 2, as in MuJoCo's viewer) with
  a non-zero alpha (checked per frame, so alpha 0 hides a geom at run time).

Two ray casters give the same hits on the primitives both support:

* ``"fast"`` (default): our own caster over the primitive types plane, sphere, capsule, ellipsoid, box and
  cylinder, vectorised over (rays x geoms of one type); geom frames are applied once per camera.
* ``"mjx"``: ``mujoco.mjx.ray`` vmapped over pixels (no cylinders: rays pass through them; meshes are
  brute-force triangles).

Measured (real scene, 24 geoms, six 128x128 cameras): on one H100 the fast caster rendered 17.6k
env-frames/s at 64 envs against 9.8k for ``"mjx"``; on 2 CPU cores about 2x ``"mjx"`` as well. Cameras must
sit outside every geom (the capsule test assumes rays start outside it).

This module imports nothing from ``anybimanual_jax`` (envs/ stands alone).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
import numpy as np

CAMERA_NAMES = ("front", "overhead", "over_shoulder_left", "over_shoulder_right", "wrist_left",
                "wrist_right")
"""The six RLBench2 cameras, in the order the observation uses."""

_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
_FAST_TYPES = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)
_MJX_TYPES = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _BOX, _MESH)
_BACKENDS = ("fast", "mjx")


@dataclasses.dataclass(frozen=True)
class CameraConfig:
  """Static camera settings.

  Attributes:
    names: camera names in the MJCF, in output order.
    height, width: image size in pixels.
    geomgroup: 6 flags, which geom groups are visible (MuJoCo's default visual groups 0-2).
    backend: "fast" (our caster) or "mjx" (mujoco.mjx.ray).
    light_dir: direction *towards* the directional light (world frame; normalised internally).
    ambient, diffuse: Lambert shading, colour * (ambient + diffuse * max(0, n . l)).
    background: rgb (0..255) of rays that hit nothing.
  """
  names: tuple[str, ...] = CAMERA_NAMES
  height: int = 128
  width: int = 128
  geomgroup: tuple[int, ...] = (1, 1, 1, 0, 0, 0)
  backend: str = "fast"
  light_dir: tuple[float, float, float] = (0.3, 0.2, 1.0)
  ambient: float = 0.35
  diffuse: float = 0.65
  background: tuple[float, float, float] = (0.0, 0.0, 0.0)

  def __post_init__(self):
    if isinstance(self.names, str) or not all(isinstance(n, str) for n in self.names):
      raise ValueError(f"names must be a tuple of camera names, got {self.names!r}")
    if len(self.names) == 0:
      raise ValueError("names must name at least one camera, got ()")
    object.__setattr__(self, "names", tuple(self.names))
    for field in ("height", "width"):
      v = getattr(self, field)
      if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{field} must be an int >= 1 (pixels), got {v!r}")
    if len(self.geomgroup) != mujoco.mjNGROUP:
      raise ValueError(
          f"geomgroup must have {mujoco.mjNGROUP} flags (one per geom group), got {self.geomgroup!r}")
    object.__setattr__(self, "geomgroup", tuple(int(bool(g)) for g in self.geomgroup))
    if self.backend not in _BACKENDS:
      raise ValueError(f"backend must be one of {_BACKENDS}, got {self.backend!r}")
    if len(self.light_dir) != 3 or not np.linalg.norm(self.light_dir) > 0:
      raise ValueError(f"light_dir must be a non-zero 3-vector, got {self.light_dir!r}")
    if len(self.background) != 3:
      raise ValueError(f"background must be an rgb triple (0..255), got {self.background!r}")


def _matvec(mat: jax.Array, vec: jax.Array) -> jax.Array:
  """mat [..., 3, 3] @ vec [..., 3] elementwise: full float32 (GPU matmuls may round to TF32) and fusible."""
  return jnp.sum(mat * vec[..., None, :], axis=-1)


# --------------------------------------------------------------------------------------------------
# Pixel rays
# --------------------------------------------------------------------------------------------------

def pixel_directions(height: int, width: int, fovy_deg) -> jax.Array:
  """Camera-frame ray directions [H, W, 3] through pixel centres, scaled to z = -1.

  With this scaling the ray parameter of a hit is its z-depth.
  """
  t = jnp.tan(jnp.radians(jnp.asarray(fovy_deg, jnp.float32)) / 2)
  ys = (1.0 - 2.0 * (jnp.arange(height, dtype=jnp.float32) + 0.5) / height) * t
  xs = (2.0 * (jnp.arange(width, dtype=jnp.float32) + 0.5) / width - 1.0) * t * (width / height)
  x, y = jnp.meshgrid(xs, ys, indexing="xy")
  return jnp.stack([x, y, -jnp.ones_like(x)], axis=-1)


# --------------------------------------------------------------------------------------------------
# Fast caster: ray-primitive distances, vectorised over [rays, geoms] (local frames)
#
# Structure of arrays: every function takes the geom sizes s = (s0, s1, s2), the ray origin o = (ox, oy,
# oz) and direction d = (dx, dy, dz) in the geom frame as separate broadcastable arrays, so everything is
# elementwise and XLA fuses it into one loop (a trailing axis of 3 is slow on CPU and GPU alike).
# --------------------------------------------------------------------------------------------------

def _roots(a, b, c):
  """Both roots of a t^2 + 2 b t + c = 0, each replaced by inf when negative or absent."""
  det = b * b - a * c
  sq = jnp.sqrt(jnp.maximum(det, 0.0))
  inv_a = 1.0 / jnp.where(jnp.abs(a) < 1e-12, 1e-12, a)
  t0 = (-b - sq) * inv_a
  t1 = (-b + sq) * inv_a
  ok = det >= 0
  return jnp.where(ok & (t0 >= 0), t0, jnp.inf), jnp.where(ok & (t1 >= 0), t1, jnp.inf)


def _dist_plane(s, o, d):
  t = -o[2] / jnp.where(d[2] < 0, d[2], -1.0)
  px, py = o[0] + t * d[0], o[1] + t * d[1]
  inside = ((s[0] <= 0) | (jnp.abs(px) <= s[0])) & ((s[1] <= 0) | (jnp.abs(py) <= s[1]))
  return jnp.where((d[2] < -1e-12) & (t >= 0) & inside, t, jnp.inf)


def _dist_sphere(s, o, d):
  t0, t1 = _roots(d[0] * d[0] + d[1] * d[1] + d[2] * d[2], d[0] * o[0] + d[1] * o[1] + d[2] * o[2],
                  o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - s[0] * s[0])
  return jnp.minimum(t0, t1)


def _dist_ellipsoid(s, o, d):
  i0, i1, i2 = 1.0 / (s[0] * s[0]), 1.0 / (s[1] * s[1]), 1.0 / (s[2] * s[2])
  t0, t1 = _roots(i0 * d[0] * d[0] + i1 * d[1] * d[1] + i2 * d[2] * d[2],
                  i0 * d[0] * o[0] + i1 * d[1] * o[1] + i2 * d[2] * o[2],
                  i0 * o[0] * o[0] + i1 * o[1] * o[1] + i2 * o[2] * o[2] - 1.0)
  return jnp.minimum(t0, t1)


def _dist_round_side(s, o, d):
  """Side of a z-axis cylinder of radius s[0], half-height s[1]."""
  r, h = s[0], s[1]
  t0, t1 = _roots(d[0] * d[0] + d[1] * d[1], d[0] * o[0] + d[1] * o[1], o[0] * o[0] + o[1] * o[1] - r * r)
  ok0 = jnp.abs(o[2] + t0 * d[2]) <= h
  ok1 = jnp.abs(o[2] + t1 * d[2]) <= h
  return jnp.minimum(jnp.where(ok0, t0, jnp.inf), jnp.where(ok1, t1, jnp.inf))


def _dist_capsule(s, o, d):
  """First hit of a ray from outside the capsule (two quadratics instead of three).

  The near root of the infinite cylinder either lies on the body (|z| <= h) or tells which cap sphere
  the ray can enter first (the capsule lies inside the infinite cylinder). A ray starting inside the
  capsule is not handled (cameras sit outside geoms).
  """
  r, h = s[0], s[1]
  a = d[0] * d[0] + d[1] * d[1]
  b = d[0] * o[0] + d[1] * o[1]
  c = o[0] * o[0] + o[1] * o[1] - r * r
  det = b * b - a * c
  t0 = (-b - jnp.sqrt(jnp.maximum(det, 0.0))) / jnp.where(a < 1e-12, 1e-12, a)
  # Rays parallel to the axis (a ~ 0) never touch the side: pick the cap on the origin's side.
  z0 = jnp.where(a < 1e-12, o[2], o[2] + t0 * d[2])
  body = (a >= 1e-12) & (jnp.abs(z0) <= h) & (t0 >= 0)
  oz = o[2] - jnp.where(z0 > 0, h, -h)
  dd = a + d[2] * d[2]
  bc = b + d[2] * oz
  cc = o[0] * o[0] + o[1] * o[1] + oz * oz - r * r
  detc = bc * bc - dd * cc
  tc = (-bc - jnp.sqrt(jnp.maximum(detc, 0.0))) / dd
  cap = (detc >= 0) & (tc >= 0)
  hit = (det >= 0) | (a < 1e-12)
  return jnp.where(hit & body, t0, jnp.where(hit & cap, tc, jnp.inf))


def _dist_cylinder(s, o, d):
  r, h = s[0], s[1]
  t = _dist_round_side(s, o, d)
  dz = jnp.where(jnp.abs(d[2]) < 1e-12, 1e-12, d[2])
  for sign in (1.0, -1.0):  # flat caps
    tc = (sign * h - o[2]) / dz
    px, py = o[0] + tc * d[0], o[1] + tc * d[1]
    t = jnp.minimum(t, jnp.where((tc >= 0) & (px * px + py * py <= r * r), tc, jnp.inf))
  return t


def _dist_box(s, o, d):
  # Slab test; a ray starting inside the box hits its exit face (as in mjx.ray).
  tnear, tfar = -jnp.inf, jnp.inf
  for i in range(3):
    inv = 1.0 / jnp.where(jnp.abs(d[i]) < 1e-12, jnp.where(d[i] < 0, -1e-12, 1e-12), d[i])
    ta, tb = (-s[i] - o[i]) * inv, (s[i] - o[i]) * inv
    tnear = jnp.maximum(tnear, jnp.minimum(ta, tb))
    tfar = jnp.minimum(tfar, jnp.maximum(ta, tb))
  hit = (tfar >= tnear) & (tfar >= 0)
  return jnp.where(hit, jnp.where(tnear >= 0, tnear, tfar), jnp.inf)


_DIST_FNS = {
    _PLANE: _dist_plane,
    _SPHERE: _dist_sphere,
    _CAPSULE: _dist_capsule,
    _ELLIPSOID: _dist_ellipsoid,
    _CYLINDER: _dist_cylinder,
    _BOX: _dist_box,
}


def _local_normal(gtype, size, p):
  """Outward surface normal in the geom frame at local hit point p (per ray; gtype, size gathered)."""
  eps = 1e-12
  # plane
  n_plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), p.shape)
  # sphere
  n_sphere = p
  # capsule: radial from the axis segment
  zc = jnp.clip(p[..., 2], -size[..., 1], size[..., 1])
  n_capsule = p - jnp.stack([jnp.zeros_like(zc), jnp.zeros_like(zc), zc], -1)
  # ellipsoid: gradient of sum (p / s)^2
  n_ellipsoid = p / jnp.maximum(jnp.square(size), eps)
  # cylinder: flat cap or radial side, whichever is closer in relative terms
  rad = jnp.sqrt(jnp.sum(p[..., :2] ** 2, -1))
  on_cap = jnp.abs(p[..., 2]) / jnp.maximum(size[..., 1], eps) > rad / jnp.maximum(size[..., 0], eps)
  n_cyl = jnp.where(on_cap[..., None],
                    jnp.stack([jnp.zeros_like(rad), jnp.zeros_like(rad), jnp.sign(p[..., 2])], -1),
                    jnp.concatenate([p[..., :2], jnp.zeros_like(p[..., :1])], -1))
  # box: the face whose |p_i| / size_i is largest
  rel = jnp.abs(p) / jnp.maximum(size, eps)
  axis = jnp.argmax(rel, -1)
  n_box = jax.nn.one_hot(axis, 3, dtype=p.dtype) * jnp.sign(p)
  n = n_plane
  for t, nt in ((_SPHERE, n_sphere), (_CAPSULE, n_capsule), (_ELLIPSOID, n_ellipsoid),
                (_CYLINDER, n_cyl), (_BOX, n_box)):
    n = jnp.where((gtype == t)[..., None], nt, n)
  return n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), eps)


# --------------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Renderer:
  """Ray-cast RGB-D renderer for a fixed set of cameras; call it as ``renderer(mjx_model, mjx_data)``.

  Build with ``make_renderer``. Attributes are static (NumPy / Python) so the object can be closed over
  by jitted functions.

  Attributes:
    config: the CameraConfig.
    cam_ids: int [C] MuJoCo camera ids, in ``config.names`` order.
    fovy: float [C] vertical fields of view (degrees) at build time (rendering reads the mjx Model's).
    intrinsics: float [C, 3, 3] OpenCV-style intrinsics (pixels, +v down, +z forward) at build time.
    geom_ids: int [G] the visible-candidate geoms (by group and supported type).
    geom_types: int [G] their MuJoCo geom types.
    all_geom_types: int [ngeom] the type of every geom of the model (for normals).
  """
  config: CameraConfig
  cam_ids: np.ndarray
  fovy: np.ndarray
  intrinsics: np.ndarray
  geom_ids: np.ndarray
  geom_types: np.ndarray
  all_geom_types: np.ndarray

  def __hash__(self):  # closed over by jit; identity hashing is enough
    return id(self)

  def __eq__(self, other):
    return self is other

  def output_shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shapes and dtypes of one (unbatched) render."""
    c, h, w = len(self.cam_ids), self.config.height, self.config.width
    return {"rgb": ((c, h, w, 3), np.float32), "depth": ((c, h, w), np.float32),
            "points": ((c, h, w, 3), np.float32), "valid": ((c, h, w), np.bool_),
            "geom_id": ((c, h, w), np.int32)}

  def __call__(self, m: mjx.Model, d: mjx.Data) -> dict[str, jax.Array]:
    """Renders all cameras of one env.

    Args:
      m: mjx.Model of the scene the renderer was built for.
      d: mjx.Data after kinematics (``mjx.forward``/``mjx.step`` or ``mjx.kinematics`` +
        ``mjx.camlight``): reads ``cam_xpos``, ``cam_xmat``, ``geom_xpos``, ``geom_xmat``.

    Returns:
      dict with rgb [C, H, W, 3] float32 (0..255), depth [C, H, W] float32 (z-depth, metres; 0 where
      invalid), points [C, H, W, 3] float32 (world; 0 where invalid), valid [C, H, W] bool,
      geom_id [C, H, W] int32 (-1 where invalid).
    """
    cfg = self.config
    c, h, w = len(self.cam_ids), cfg.height, cfg.width
    cam_pos = d.cam_xpos[self.cam_ids]  # [C, 3]
    cam_mat = d.cam_xmat[self.cam_ids]  # [C, 3, 3]
    fovy = m.cam_fovy[self.cam_ids]
    dirs_cam = jax.vmap(lambda f: pixel_directions(h, w, f))(fovy)  # [C, H, W, 3], z = -1
    dirs = _matvec(cam_mat[:, None, None], dirs_cam).reshape(c, h * w, 3)

    if cfg.backend == "mjx":
      cast = lambda o, v: jax.vmap(
          lambda vv: mjx.ray(m, d, o, vv, geomgroup=cfg.geomgroup))(v)
      # mjx.ray maps rays to geom frames with matmuls, which GPUs may round to TF32 (mm errors).
      with jax.default_matmul_precision("float32"):
        t, gid = jax.vmap(cast)(cam_pos, dirs)  # [C, HW]
      t = jnp.where(gid >= 0, t, jnp.inf)
    else:
      t, gid = jax.vmap(lambda o, v: self._cast_fast(m, d, o, v))(cam_pos, dirs)

    valid = gid >= 0
    t0 = jnp.where(valid, t, 0.0)
    points = cam_pos[:, None, :] + t0[..., None] * dirs
    gidc = jnp.maximum(gid, 0)

    # Normal at the hit, in the hit geom's frame, then world; facing the camera.
    gpos, gmat = d.geom_xpos[gidc], d.geom_xmat[gidc]  # [C, HW, 3], [C, HW, 3, 3]
    p_local = _matvec(jnp.swapaxes(gmat, -1, -2), points - gpos)
    gtype = jnp.asarray(self.all_geom_types)[gidc]
    n_local = _local_normal(gtype, m.geom_size[gidc], p_local)
    normal = _matvec(gmat, n_local)
    normal = jnp.where(jnp.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)

    light = np.asarray(cfg.light_dir, np.float32)
    light = light / np.linalg.norm(light)
    shade = cfg.ambient + cfg.diffuse * jnp.maximum(jnp.sum(normal * light, -1), 0.0)
    rgba = self._geom_rgba(m)[gidc]
    rgb = jnp.clip(rgba[..., :3] * shade[..., None], 0.0, 1.0) * 255.0
    rgb = jnp.where(valid[..., None], rgb, jnp.asarray(cfg.background, jnp.float32))

    return {
        "rgb": rgb.reshape(c, h, w, 3).astype(jnp.float32),
        "depth": t0.reshape(c, h, w).astype(jnp.float32),
        "points": jnp.where(valid[..., None], points, 0.0).reshape(c, h, w, 3),
        "valid": valid.reshape(c, h, w),
        "geom_id": jnp.where(valid, gid, -1).reshape(c, h, w).astype(jnp.int32),
    }

  # -- internals ----------------------------------------------------------------------------------

  @staticmethod
  def _geom_rgba(m: mjx.Model) -> jax.Array:
    """Per-geom rgba [ngeom, 4]: the material's when the geom has one."""
    matid = jnp.asarray(m.geom_matid)
    if m.mat_rgba.shape[0] == 0:
      return m.geom_rgba
    mat = m.mat_rgba[jnp.maximum(matid, 0)]
    return jnp.where((matid >= 0)[:, None], mat, m.geom_rgba)

  def _cast_fast(self, m: mjx.Model, d: mjx.Data, origin: jax.Array, dirs: jax.Array):
    """One camera: origin [3], dirs [R, 3] -> (t [R], geom_id [R]) with t = inf, id -1 on a miss."""
    ids = self.geom_ids
    if ids.size == 0:
      return jnp.full(dirs.shape[:1], jnp.inf), jnp.full(dirs.shape[:1], -1, jnp.int32)
    visible = self._geom_rgba(m)[ids, 3] != 0  # [G], dynamic
    mat = d.geom_xmat[ids]  # [G, 3, 3]; local = mat^T world
    rel = origin - d.geom_xpos[ids]
    o_local = _matvec(jnp.swapaxes(mat, -1, -2), rel)  # [G, 3]
    size = m.geom_size[ids]
    dw = [dirs[:, j:j + 1] for j in range(3)]  # [R, 1] each
    ts = []
    for gtype in np.unique(self.geom_types):  # static loop over types present, geoms grouped by type
      sel = np.nonzero(self.geom_types == gtype)[0]
      mt = mat[sel]
      dl = tuple(sum(dw[j] * mt[None, :, j, i] for j in range(3)) for i in range(3))  # [R, Gt] each
      ol = tuple(o_local[sel, i][None] for i in range(3))
      sl = tuple(size[sel, i][None] for i in range(3))
      t = _DIST_FNS[int(gtype)](sl, ol, dl)
      ts.append(jnp.where(visible[sel][None], t, jnp.inf))
    order = np.concatenate([np.nonzero(self.geom_types == g)[0] for g in np.unique(self.geom_types)])
    t = jnp.concatenate(ts, axis=-1) if len(ts) > 1 else ts[0]  # [R, G] in `order`
    gid = jnp.broadcast_to(jnp.asarray(ids[order], jnp.int32), t.shape)
    best, gid = _min_with_id(t, gid)
    return best, jnp.where(jnp.isinf(best), -1, gid)


def _min_with_id(t: jax.Array, ids: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(min, id at the min) over the last axis in one variadic reduction, so the distances feeding it are
  computed once (a separate min and argmin can make XLA evaluate the whole intersection math twice).
  Ties go to the smaller id."""
  def pick(a, b):
    take_a = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))
    return jnp.where(take_a, a[0], b[0]), jnp.where(take_a, a[1], b[1])
  return jax.lax.reduce((t, ids), (jnp.array(jnp.inf, t.dtype), jnp.array(np.iinfo(np.int32).max, ids.dtype)),
                        pick, (t.ndim - 1,))


def make_renderer(mj_model: mujoco.MjModel, config: CameraConfig = CameraConfig()) -> Renderer:
  """Builds a Renderer for the named cameras of ``mj_model``.

  Raises:
    ValueError: a camera name is missing, a camera uses sensor-size intrinsics, the model has no
      material (mjx.ray needs one), or the "fast" backend would have to draw a mesh.
  """
  if not isinstance(config, CameraConfig):
    raise ValueError(f"config must be a CameraConfig, got {type(config).__name__}")
  cam_ids = []
  for name in config.names:
    cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
      known = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)]
      raise ValueError(f"config.names: no camera named {name!r} in the model (cameras: {known})")
    if np.any(mj_model.cam_sensorsize[cid] > 0):
      raise ValueError(
          f"camera {name!r} uses sensorsize/focal intrinsics; only fovy cameras are supported")
    cam_ids.append(cid)
  cam_ids = np.asarray(cam_ids, np.int32)
  fovy = np.asarray(mj_model.cam_fovy[cam_ids], np.float64)
  intrinsics = np.stack([_intrinsics(config.height, config.width, f) for f in fovy])

  group_ok = np.asarray(config.geomgroup, bool)[np.clip(mj_model.geom_group, 0, mujoco.mjNGROUP - 1)]
  types = np.asarray(mj_model.geom_type)
  supported = _FAST_TYPES if config.backend == "fast" else _MJX_TYPES
  if config.backend == "fast":
    meshes = np.nonzero(group_ok & (types == _MESH))[0]
    if meshes.size:
      raise ValueError(
          f"backend 'fast' does not draw meshes (geoms {meshes.tolist()} are meshes in visible "
          "groups): hide them through geomgroup or use backend='mjx'")
  elif mj_model.nmat == 0:
    raise ValueError("backend 'mjx': the model needs at least one material (mjx.ray indexes mat_rgba)")
  keep = group_ok & np.isin(types, supported)
  geom_ids = np.nonzero(keep)[0].astype(np.int32)
  r = Renderer(config=config, cam_ids=cam_ids, fovy=fovy, intrinsics=intrinsics, geom_ids=geom_ids,
               geom_types=types[geom_ids].astype(np.int32), all_geom_types=types.astype(np.int32))
  return r


def _intrinsics(height: int, width: int, fovy_deg: float) -> np.ndarray:
  f = 0.5 * height / math.tan(math.radians(float(fovy_deg)) / 2)
  return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def render_batch(renderer: Renderer, m: mjx.Model, d: mjx.Data) -> dict[str, jax.Array]:
  """Renders a batch of envs: ``d`` has a leading batch axis, ``m`` is shared. Outputs get [B, ...]."""
  return jax.vmap(renderer, in_axes=(None, 0))(m, d)
