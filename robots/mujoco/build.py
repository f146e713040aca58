"""Turn a :class:`~xrtk.robots.models.Scene` into a MuJoCo model.

The robot comes from the scene's URDF text, loaded as is into ``mujoco.MjSpec`` (fixed links kept
as bodies, so tool and camera frames exist); this module only adds what a simulator needs around
it: position actuators with the scene's gains, joint armature and damping, gravity compensation on
the robot's bodies, equality constraints for mimic joints, an optional planar omnidirectional base
(slide x, slide y, hinge yaw, velocity servos), cameras, light, floor and the scene's boxes.
Collision filtering: robot geoms (contype 2, conaffinity 1) touch the world and objects
(contype 1, conaffinity 3) but never each other. Collision geoms are in group 3 (not drawn).
"""

from __future__ import annotations

import mujoco
import numpy as np

from xrtk.robots.models.scene import Scene
from xrtk.robots.models.urdf import matrix_from_rpy
from xrtk.types import matrix_to_quat

#: camera looking along the body's +X with +Z up: camera -Z = body +X, camera +Y = body +Z
_CAMERA_R = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
BASE_JOINTS = ("base_x", "base_y", "base_yaw")
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
WORLD_CONTYPE, WORLD_CONAFFINITY = 1, 3
BASE_GAIN = 20000.0  # velocity servo gain of the planar base (N s/m, N m s/rad): ~5 ms time constant


def _wxyz(q_xyzw: np.ndarray) -> list[float]:
    return [float(q_xyzw[3]), float(q_xyzw[0]), float(q_xyzw[1]), float(q_xyzw[2])]


def camera_quat() -> list[float]:
    """MuJoCo (w, x, y, z) quaternion of a camera looking along its body's +X, +Z up."""
    return _wxyz(matrix_to_quat(_CAMERA_R))


def look_at_quat(pos: np.ndarray, target: np.ndarray) -> list[float]:
    """MuJoCo quaternion of a camera at ``pos`` looking at ``target`` with world +Z up."""
    back = pos - target
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 0.0, 1.0], back)
    if np.linalg.norm(right) < 1e-9:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return _wxyz(matrix_to_quat(np.column_stack([right, up, back])))


def build_spec(scene: Scene, offscreen_size: tuple[int, int] = (1920, 1080)) -> mujoco.MjSpec:
    """The full MuJoCo model of ``scene`` as an (uncompiled) ``MjSpec``."""
    spec = mujoco.MjSpec.from_string(scene.urdf_text)
    spec.modelname = scene.name
    spec.option.timestep = scene.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    _visual(spec, offscreen_size)
    _robot_bodies(spec)
    root = spec.worldbody.first_body()
    root.pos = list(scene.root_xyz)
    root.quat = _wxyz(matrix_to_quat(matrix_from_rpy(scene.root_rpy)))
    if scene.base:
        _planar_base(spec, root)
    _servos(spec, scene)
    _cameras(spec, scene)
    _world(spec, scene)
    if scene.mj_hook is not None:
        scene.mj_hook(spec)
    return spec


def _visual(spec: mujoco.MjSpec, offscreen_size: tuple[int, int]) -> None:
    spec.visual.quality.offsamples = 0  # no MSAA: software GL renders ~15x faster
    spec.visual.quality.shadowsize = 0
    spec.visual.global_.offwidth, spec.visual.global_.offheight = offscreen_size
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]


def _robot_bodies(spec: mujoco.MjSpec) -> None:
    """Gravity compensation on every robot body; URDF collisions touch the world, never the robot."""
    for b in spec.bodies:
        if b.name != "world":
            b.gravcomp = 1.0
    for g in spec.geoms:
        if g.contype or g.conaffinity:  # a URDF <collision>
            g.contype, g.conaffinity, g.group = ROBOT_CONTYPE, ROBOT_CONAFFINITY, 3
            g.friction = [1.5, 0.01, 0.001]
        else:
            g.group = 1


def _planar_base(spec: mujoco.MjSpec, root) -> None:
    """The root body gains a planar joint chain with velocity servos; the base never touches the floor."""
    for name, kind, axis in (
        ("base_x", mujoco.mjtJoint.mjJNT_SLIDE, [1, 0, 0]),
        ("base_y", mujoco.mjtJoint.mjJNT_SLIDE, [0, 1, 0]),
        ("base_yaw", mujoco.mjtJoint.mjJNT_HINGE, [0, 0, 1]),
    ):
        j = root.add_joint(name=name, type=kind, axis=axis)
        j.damping = [1.0, 0.0, 0.0]
        a = spec.add_actuator(name=f"{name}_vel", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_velocity(kv=BASE_GAIN)
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-50000, 50000]


def _servos(spec: mujoco.MjSpec, scene: Scene) -> None:
    """A position servo per commanded joint (the scene's gains), mimic joints as equality constraints."""
    for j in spec.joints:  # vendor URDF <dynamics> (e.g. Allegro: friction 5-12 N m) would freeze the servos
        j.frictionloss = 0.0
        j.damping = [0.0, 0.0, 0.0]  # a 3-vector in MuJoCo 4.x
    limits = scene.joint_limits()
    for name in scene.joints:
        j = spec.joint(name)
        if j is None:
            raise ValueError(f"scene {scene.name}: joint {name!r} is not in the model")
        lo, hi, _vel, effort = limits[name]
        kp, kv = scene.gains.get(name, (100.0, 5.0))
        j.armature = scene.armature
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=kp, kv=kv)
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo)]  # room for the velocity feed-forward
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-effort, effort]
    for follower, m in scene.mimic.items():
        spec.joint(follower).armature = scene.armature
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_JOINT,
            name1=follower,
            name2=m.leader,
            data=[m.offset, m.multiplier] + [0.0] * 10,
        )


def _cameras(spec: mujoco.MjSpec, scene: Scene) -> None:
    for cam in scene.cameras:
        if not cam.link:
            spec.worldbody.add_camera(
                name=cam.name,
                fovy=cam.fovy_deg,
                pos=list(cam.pos),
                quat=look_at_quat(np.array(cam.pos), np.array(cam.lookat)),
            )
            continue
        body = spec.body(cam.link)
        if body is None:
            raise ValueError(f"scene {scene.name}: camera {cam.name!r} is on missing link {cam.link!r}")
        body.add_camera(name=cam.name, fovy=cam.fovy_deg, quat=camera_quat())


def _world(spec: mujoco.MjSpec, scene: Scene) -> None:
    """Sky, lights, floor and the scene's boxes (fixed or free objects)."""
    sky = spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        width=64,
        height=64,
    )
    sky.rgb1, sky.rgb2 = [0.75, 0.8, 0.86], [0.35, 0.38, 0.42]
    wb = spec.worldbody
    wb.add_light(name="sun", pos=[0.5, 0, 3.0], dir=[0, 0, -1], castshadow=False, diffuse=[0.7, 0.7, 0.7])
    wb.add_light(
        name="fill", pos=[2.0, 1.5, 2.0], dir=[-1, -0.7, -1], castshadow=False, diffuse=[0.3, 0.3, 0.3]
    )
    floor = wb.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], rgba=[0.82, 0.84, 0.86, 1]
    )
    floor.contype, floor.conaffinity = WORLD_CONTYPE, WORLD_CONAFFINITY
    for box in scene.world:
        if box.free:
            body = wb.add_body(name=box.name, pos=list(box.pos))
            body.add_freejoint(name=f"{box.name}_free")
            g = body.add_geom(
                name=box.name,
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[s / 2 for s in box.size],
                rgba=list(box.rgba),
                mass=box.mass,
            )
        else:
            g = wb.add_geom(
                name=box.name,
                type=mujoco.mjtGeom.mjGEOM_BOX,
                pos=list(box.pos),
                size=[s / 2 for s in box.size],
                rgba=list(box.rgba),
            )
        g.contype, g.conaffinity = WORLD_CONTYPE, WORLD_CONAFFINITY
        g.friction = [1.2, 0.01, 0.001]


def compile_scene(scene: Scene) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Compile ``scene`` and put the robot in its home pose (objects settle from their given poses)."""
    model = build_spec(scene).compile()
    data = mujoco.MjData(model)
    for name, q in scene.home.items():
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        data.qpos[model.jnt_qposadr[jid]] = q
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        if aid >= 0:
            data.ctrl[aid] = q
    for follower, m in scene.mimic.items():
        jf = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, follower)
        jl = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, m.leader)
        data.qpos[model.jnt_qposadr[jf]] = m.multiplier * data.qpos[model.jnt_qposadr[jl]] + m.offset
    mujoco.mj_forward(model, data)
    return model, data
