"""A scene as plain data (parts with poses and classes), and its compilation into MuJoCo.

World builders (``indoor``, ``outdoor``) only fill a :class:`Scene`; :func:`compile_scene` turns
it into an ``MjModel`` plus the geom-id → class table the renderer needs. Nothing here draws
random numbers: variation lives in the builders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim_worlds.mj import mujoco as mj

#: Parts that reach below this height (m) block the ground robot.
BLOCKING_HEIGHT = 1.2
#: Parts whose top is at most this high above the ground (m) are driven over: paving, sidewalks
#: with their kerb, floors. (At 0.03 m, the outdoor road, sidewalks and paths blocked the robot
#: and the tours never left the yards.)
DRIVE_OVER = 0.1


def yaw_quat(yaw: float) -> list[float]:
    """MuJoCo quaternion (w, x, y, z) of a rotation by ``yaw`` radians about +z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def quat_mul(a: list[float], b: list[float]) -> list[float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


def quat_to_mat(q: list[float]) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class Texture:
    """A 2D texture from an (H, W, 3) uint8 buffer."""

    name: str
    image: np.ndarray


@dataclass
class Material:
    name: str
    rgba: tuple = (1.0, 1.0, 1.0, 1.0)
    texture: str | None = None
    texrepeat: tuple = (1.0, 1.0)
    texuniform: bool = False
    specular: float = 0.1
    shininess: float = 0.2
    emission: float = 0.0


@dataclass
class Mesh:
    name: str
    vertices: np.ndarray  # (N, 3) float
    faces: np.ndarray  # (M, 3) int


@dataclass
class Part:
    """One geom: a MuJoCo primitive (box, cylinder, sphere, capsule, ellipsoid, plane) or a mesh.

    ``size`` follows MuJoCo (half-extents for boxes, radius/half-length for cylinders).
    """

    cls: int
    type: str
    size: tuple
    pos: tuple
    quat: tuple = (1.0, 0.0, 0.0, 0.0)
    material: str | None = None
    rgba: tuple | None = None
    mesh: str | None = None

    def world_points(self, meshes: dict[str, Mesh]) -> np.ndarray:
        """Corner points of the part's bounding shape in world coordinates (for footprints)."""
        R = quat_to_mat(list(self.quat))
        s = self.size
        if self.type == "mesh":
            local = meshes[self.mesh].vertices
        elif self.type == "box":
            local = np.array([[x, y, z] for x in (-s[0], s[0]) for y in (-s[1], s[1]) for z in (-s[2], s[2])])
        elif self.type in ("cylinder", "capsule"):
            r, h = s[0], s[1] + (s[0] if self.type == "capsule" else 0.0)
            ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
            ring = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
            local = np.concatenate([np.c_[ring, np.full(12, -h)], np.c_[ring, np.full(12, h)]])
        elif self.type == "sphere":
            local = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * s[0]
        elif self.type == "ellipsoid":
            local = np.array([[x * s[0], y * s[1], z * s[2]] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        else:
            raise ValueError(f"no footprint for part type {self.type!r}")
        return local @ R.T + np.asarray(self.pos)


@dataclass
class Light:
    pos: tuple
    dir: tuple
    diffuse: tuple
    directional: bool = False
    specular: tuple = (0.1, 0.1, 0.1)
    attenuation: tuple = (1.0, 0.0, 0.0)


@dataclass
class HeightField:
    """Terrain: heights (nrow, ncol) in metres over a (2·half_x) × (2·half_y) square centred at 0."""

    heights: np.ndarray
    half_x: float
    half_y: float
    material: str
    cls: int

    def height_at(self, x: float, y: float) -> float:
        nrow, ncol = self.heights.shape
        c = (x + self.half_x) / (2 * self.half_x) * (ncol - 1)
        r = (y + self.half_y) / (2 * self.half_y) * (nrow - 1)
        c0, r0 = int(np.clip(np.floor(c), 0, ncol - 2)), int(np.clip(np.floor(r), 0, nrow - 2))
        fc, fr = c - c0, r - r0
        h = self.heights
        return float(
            (1 - fr) * ((1 - fc) * h[r0, c0] + fc * h[r0, c0 + 1]) + fr * ((1 - fc) * h[r0 + 1, c0] + fc * h[r0 + 1, c0 + 1])
        )


@dataclass
class Scene:
    """Everything a world is: parts with classes, looks, lights and where robots may drive."""

    world: str
    bounds: tuple  # (xmin, ymin, xmax, ymax) of the area the ground robot may use
    parts: list[Part] = field(default_factory=list)
    materials: list[Material] = field(default_factory=list)
    textures: list[Texture] = field(default_factory=list)
    meshes: list[Mesh] = field(default_factory=list)
    lights: list[Light] = field(default_factory=list)
    heightfield: HeightField | None = None
    headlight: tuple = (0.3, 0.3)  # (ambient, diffuse) grey levels
    sky: tuple | None = None  # (top rgb, horizon rgb) of a gradient skybox, None = no sky
    goals: list[tuple] = field(default_factory=list)  # places the robot's tour visits
    zfar: float = 60.0
    #: extra polygons (N, 2) the robot must not enter although no part stands there (e.g. hills)
    keep_out: list[np.ndarray] = field(default_factory=list)
    #: a closed loop of waypoints (x, y) the tour follows in order from a random one (empty: the
    #: tour visits ``goals`` in random order instead)
    route: list[tuple] = field(default_factory=list)

    def add(self, part: Part) -> Part:
        self.parts.append(part)
        return part

    def box(self, cls: int, center, half, yaw: float = 0.0, material=None, rgba=None) -> Part:
        return self.add(Part(cls, "box", tuple(half), tuple(center), tuple(yaw_quat(yaw)), material, rgba))

    def footprints(self) -> list[np.ndarray]:
        """XY convex polygons of every part that blocks the ground robot."""
        meshes = {m.name: m for m in self.meshes}
        out = []
        for p in self.parts:
            if p.type == "plane":
                continue
            pts = p.world_points(meshes)
            zmin = pts[:, 2].min()
            ground = self.heightfield.height_at(p.pos[0], p.pos[1]) if self.heightfield else 0.0
            if zmin - ground < BLOCKING_HEIGHT and pts[:, 2].max() - ground > DRIVE_OVER:
                out.append(pts[:, :2])
        return out + list(self.keep_out)

    def ground_height(self, x: float, y: float) -> float:
        """Height (m) of what the robot's wheels stand on at (x, y): the terrain (0 without one) or
        the top of a flat box part it drives over (a sidewalk, a driveway) there."""
        base = self.heightfield.height_at(x, y) if self.heightfield else 0.0
        top = base
        for p in self._flat_boxes():
            c, s = p.quat[0], p.quat[3]  # yaw-only quaternion: (cos θ/2, 0, 0, sin θ/2)
            cos, sin = c * c - s * s, 2 * c * s
            dx, dy = x - p.pos[0], y - p.pos[1]
            if abs(cos * dx + sin * dy) <= p.size[0] and abs(-sin * dx + cos * dy) <= p.size[1]:
                top = max(top, p.pos[2] + p.size[2])
        return max(0.0, top)

    def _flat_boxes(self) -> list[Part]:
        if getattr(self, "_flat_cache", None) is None or self._flat_cache[0] != len(self.parts):
            flat = []
            for p in self.parts:
                if p.type != "box" or abs(p.quat[1]) > 1e-9 or abs(p.quat[2]) > 1e-9:
                    continue
                ground = self.heightfield.height_at(p.pos[0], p.pos[1]) if self.heightfield else 0.0
                if 0.0 < p.pos[2] + p.size[2] - ground <= DRIVE_OVER:
                    flat.append(p)
            self._flat_cache = (len(self.parts), flat)
        return self._flat_cache[1]


# --------------------------------------------------------------------------- robots

GROUND_CAMERA = "ground_cam"
DRONE_CAMERA = "drone_cam"
GROUND_BODY = "ground_robot"
DRONE_BODY = "drone"
GIMBAL_BODY = "drone_gimbal"

#: Camera frame for a body looking along its +x with +z up (MuJoCo cameras look along −z).
_FORWARD_XYAXES = [0, -1, 0, 0, 0, 1]


@dataclass
class CompiledScene:
    model: object  # mujoco.MjModel
    geom_class: np.ndarray  # (ngeom,) uint8 class id per geom
    background_class: int
    ground_cam: int
    drone_cam: int
    ground_mocap: int
    drone_mocap: int
    gimbal_mocap: int


def _add_ground_robot(spec, cls: int, cam_height: float, fovy: float) -> None:
    body = spec.worldbody.add_body(name=GROUND_BODY, mocap=True)
    grey, dark, accent = [0.25, 0.25, 0.28, 1], [0.05, 0.05, 0.05, 1], [0.9, 0.45, 0.05, 1]
    body.add_geom(type=mj.mjtGeom.mjGEOM_BOX, size=[0.25, 0.2, 0.1], pos=[0, 0, 0.17], rgba=grey)
    body.add_geom(type=mj.mjtGeom.mjGEOM_BOX, size=[0.18, 0.16, 0.04], pos=[-0.02, 0, 0.31], rgba=accent)
    for x in (-0.16, 0.16):
        for y in (-0.22, 0.22):
            body.add_geom(type=mj.mjtGeom.mjGEOM_CYLINDER, size=[0.08, 0.03], pos=[x, y, 0.08],
                          quat=[0.7071068, 0.7071068, 0, 0], rgba=dark)
    body.add_geom(type=mj.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, (cam_height - 0.33) / 2 + 0.01],
                  pos=[0.17, 0, (cam_height + 0.33) / 2], rgba=dark)
    body.add_geom(type=mj.mjtGeom.mjGEOM_BOX, size=[0.015, 0.05, 0.015], pos=[0.19, 0, cam_height], rgba=dark)
    body.add_camera(name=GROUND_CAMERA, pos=[0.21, 0, cam_height], xyaxes=_FORWARD_XYAXES, fovy=fovy)
    for g in body.geoms:
        g.userdata = [cls]


def _add_drone(spec, cls: int, fovy: float) -> None:
    body = spec.worldbody.add_body(name=DRONE_BODY, mocap=True, pos=[0, 0, 5])
    dark, red = [0.1, 0.1, 0.12, 1], [0.8, 0.1, 0.1, 1]
    body.add_geom(type=mj.mjtGeom.mjGEOM_BOX, size=[0.08, 0.06, 0.03], rgba=dark)
    for k in range(4):
        a = math.pi / 4 + k * math.pi / 2
        c, s = math.cos(a), math.sin(a)
        body.add_geom(type=mj.mjtGeom.mjGEOM_BOX, size=[0.09, 0.01, 0.008], pos=[0.09 * c, 0.09 * s, 0.01],
                      quat=yaw_quat(a), rgba=dark)
        body.add_geom(type=mj.mjtGeom.mjGEOM_CYLINDER, size=[0.06, 0.004], pos=[0.18 * c, 0.18 * s, 0.025],
                      rgba=red if k < 2 else dark)
    for g in body.geoms:
        g.userdata = [cls]
    gimbal = spec.worldbody.add_body(name=GIMBAL_BODY, mocap=True, pos=[0, 0, 5])
    gimbal.add_camera(name=DRONE_CAMERA, pos=[0, 0, 0], xyaxes=_FORWARD_XYAXES, fovy=fovy)


def compile_scene(
    scene: Scene,
    image_size: int,
    robot_class: int,
    background_class: int,
    ground_fovy: float,
    drone_fovy: float,
    ground_cam_height: float,
) -> CompiledScene:
    """Build the MjModel of ``scene`` with both robots (mocap bodies carrying the cameras)."""
    from sim_worlds.meshing import Palette, merge_parts  # meshing builds on this module

    spec = mj.MjSpec()
    spec.modelname = f"caml_{scene.world}"
    vis = spec.visual
    vis.quality.shadowsize = 0
    vis.quality.offsamples = 0
    vis.global_.offwidth = max(image_size, 64)
    vis.global_.offheight = max(image_size, 64)
    spec.stat.extent = 1.0  # so that znear/zfar below are metres (REFERENCE §3: clip = z × extent)
    vis.map.znear = 0.03
    vis.map.zfar = scene.zfar
    vis.headlight.ambient = [scene.headlight[0]] * 3
    vis.headlight.diffuse = [scene.headlight[1]] * 3
    vis.headlight.specular = [0.05] * 3
    vis.rgba.haze = [1, 1, 1, 1]

    if scene.sky is not None:
        top, horizon = scene.sky
        spec.add_texture(name="sky", type=mj.mjtTexture.mjTEXTURE_SKYBOX, builtin=mj.mjtBuiltin.mjBUILTIN_GRADIENT,
                         rgb1=list(top), rgb2=list(horizon), width=64, height=64)
    for t in scene.textures:
        img = np.ascontiguousarray(t.image, dtype=np.uint8)
        tex = spec.add_texture(name=t.name, type=mj.mjtTexture.mjTEXTURE_2D, width=img.shape[1], height=img.shape[0],
                               nchannel=3)
        tex.data = img.tobytes()
    for m in scene.materials:
        mat = spec.add_material(name=m.name, rgba=list(m.rgba), texrepeat=list(m.texrepeat), texuniform=m.texuniform,
                                specular=m.specular, shininess=m.shininess, emission=m.emission)
        if m.texture:
            mat.textures[mj.mjtTextureRole.mjTEXROLE_RGB] = m.texture
    for me in scene.meshes:
        spec.add_mesh(name=me.name, uservert=np.asarray(me.vertices, float).ravel().tolist(),
                      userface=np.asarray(me.faces, int).ravel().tolist())

    world = spec.worldbody
    if scene.heightfield is not None:
        hf = scene.heightfield
        h = np.asarray(hf.heights, float)
        lo, hi = float(h.min()), float(h.max())
        span = max(hi - lo, 1e-3)
        nrow, ncol = h.shape
        spec.add_hfield(name="terrain", size=[hf.half_x, hf.half_y, span, 0.5], nrow=nrow, ncol=ncol,
                        userdata=((h - lo) / span).ravel().tolist())
        g = world.add_geom(type=mj.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain", pos=[0, 0, lo], material=hf.material)
        g.userdata = [hf.cls]
    palette = Palette()
    merged = merge_parts(scene.parts, {m.name: m for m in scene.meshes}, {m.name: m.texrepeat for m in scene.materials},
                         palette)
    tex = spec.add_texture(name="palette", type=mj.mjtTexture.mjTEXTURE_2D, width=palette.image().shape[1],
                           height=palette.image().shape[0], nchannel=3)
    tex.data = palette.image().tobytes()
    pal = spec.add_material(name="palette", specular=0.15, shininess=0.3)
    pal.textures[mj.mjtTextureRole.mjTEXROLE_RGB] = "palette"
    for k, (cls, material, V, N, UV, F) in enumerate(merged):
        name = f"merged{k}"
        mesh = spec.add_mesh(name=name, uservert=V.ravel().tolist(), usernormal=N.ravel().tolist(),
                             usertexcoord=UV.ravel().tolist(), userface=F.ravel().tolist())
        mesh.inertia = mj.mjtMeshInertia.mjMESH_INERTIA_SHELL
        g = world.add_geom(type=mj.mjtGeom.mjGEOM_MESH, meshname=name, material=material or "palette")
        g.userdata = [cls]
    for li in scene.lights:
        world.add_light(pos=list(li.pos), dir=list(li.dir), diffuse=list(li.diffuse), specular=list(li.specular),
                        attenuation=list(li.attenuation), castshadow=False,
                        type=mj.mjtLightType.mjLIGHT_DIRECTIONAL if li.directional else mj.mjtLightType.mjLIGHT_SPOT,
                        cutoff=80.0, exponent=1.0)
    _add_ground_robot(spec, robot_class, ground_cam_height, ground_fovy)
    _add_drone(spec, robot_class, drone_fovy)
    for g in spec.geoms:
        g.contype = 0
        g.conaffinity = 0
    # The scene is static apart from the mocap robots: skip mass computations of meshes.
    spec.compiler.inertiafromgeom = mj.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.nuser_geom = 1
    model = spec.compile()
    geom_class = np.asarray(model.geom_user[:, 0], dtype=np.uint8).copy()

    def body_mocap(name):
        return int(model.body_mocapid[mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, name)])

    return CompiledScene(
        model=model,
        geom_class=geom_class,
        background_class=background_class,
        ground_cam=mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, GROUND_CAMERA),
        drone_cam=mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, DRONE_CAMERA),
        ground_mocap=body_mocap(GROUND_BODY),
        drone_mocap=body_mocap(DRONE_BODY),
        gimbal_mocap=body_mocap(GIMBAL_BODY),
    )
