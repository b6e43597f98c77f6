"""The shared scene: physics options, table, tablecloth textures, lights, the third-person camera.

The shift flags reproduce the paper's generalisation conditions (appendix "Generalization condition
details"); each changes only appearance, never geometry or the start pose.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any

import numpy as np

from lerobot_lift.sim.layout import MAX_IMAGE_SIZE
from lerobot_lift.sim.mjcf import section, sub

TIMESTEP = 0.002  # s, physics step (a task may use another, LIFTTask.timestep)
CONTROL_HZ = 10  # policy rate of the paper's robot


# The table's cloth, as MJCF texture and material attributes: the default and the paper's shifted one.
TABLECLOTHS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    # Rough cartoon-style brown cloth: coarse checks speckled with dark marks.
    "default": (
        dict(
            builtin="checker",
            rgb1=(0.55, 0.36, 0.20),
            rgb2=(0.47, 0.30, 0.16),
            mark="random",
            random=0.08,
            markrgb=(0.25, 0.14, 0.07),
        ),
        dict(texrepeat=(6, 6), specular=0.0, shininess=0.0),
    ),
    # Smoother yellow cloth with soft "brush stroke" dabs (oil-painting look).
    "alt": (
        dict(
            builtin="gradient",
            rgb1=(0.93, 0.80, 0.35),
            rgb2=(0.80, 0.62, 0.22),
            mark="random",
            random=0.03,
            markrgb=(0.98, 0.90, 0.55),
        ),
        dict(texrepeat=(3, 3), specular=0.2, shininess=0.3),
    ),
}


@dataclass(frozen=True)
class ShiftFlags:
    """Appearance shifts of the paper's generalisation study. All off is the in-distribution setting."""

    blue_towel: bool = False
    alt_tablecloth: bool = False
    purple_light: bool = False
    grey_book: bool = False


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray, right_hint: np.ndarray) -> np.ndarray:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` (cameras look down their -z)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    x = np.asarray(right_hint, float) - np.dot(right_hint, forward) * forward
    x /= np.linalg.norm(x)
    y = np.cross(-forward, x)
    return np.concatenate([x, y])


def new_scene(
    model_name: str, flags: ShiftFlags, front_target: tuple[float, float, float], timestep: float = TIMESTEP
) -> ET.Element:
    """Root MJCF element with options, visuals, the textured table at z=0, lights and the front camera."""
    root = ET.Element("mujoco", {"model": model_name})
    sub(root, "compiler", angle="radian", autolimits=True)
    # `discrete` integrates flex elasticity and actuator damping implicitly; Newton is its best solver.
    sub(
        root,
        "option",
        timestep=timestep,
        integrator="discrete",
        solver="Newton",
        tolerance=1e-6,
        cone="pyramidal",
    )
    visual = section(root, "visual")
    # Shadows cost ~90% of the render time on software GL; reflections are off for the same reason.
    sub(visual, "quality", shadowsize=0, offsamples=0)
    sub(
        visual,
        "headlight",
        ambient=(0.35, 0.35, 0.35),
        diffuse=(0.45, 0.45, 0.45),
        specular=(0.05, 0.05, 0.05),
    )
    sub(visual, "global", offwidth=MAX_IMAGE_SIZE, offheight=MAX_IMAGE_SIZE)
    sub(visual, "map", znear=0.005, zfar=20.0)

    asset = section(root, "asset")
    texture, material = TABLECLOTHS["alt" if flags.alt_tablecloth else "default"]
    sub(asset, "texture", name="tablecloth", type="2d", **texture, width=256, height=256)
    sub(asset, "material", name="tablecloth", texture="tablecloth", **material)
    sub(
        asset,
        "texture",
        name="sky",
        type="skybox",
        builtin="gradient",
        rgb1=(0.55, 0.58, 0.62),
        rgb2=(0.15, 0.16, 0.18),
        width=64,
        height=64,
    )
    sub(asset, "material", name="robot_dark", rgba=(0.15, 0.15, 0.17, 1), specular=0.3)
    sub(asset, "material", name="robot_light", rgba=(0.85, 0.86, 0.88, 1), specular=0.3)
    sub(asset, "material", name="pad", rgba=(0.10, 0.10, 0.10, 1))

    world = section(root, "worldbody")
    sub(
        world,
        "light",
        name="top",
        pos=(0.3, 0.0, 1.6),
        dir=(0, 0, -1),
        directional=True,
        castshadow=False,
        diffuse=(0.55, 0.55, 0.55),
        specular=(0.1, 0.1, 0.1),
    )
    if flags.purple_light:
        sub(
            world,
            "light",
            name="purple",
            pos=(0.35, 0.9, 0.5),
            dir=(0.0, -1.0, -0.45),
            directional=True,
            castshadow=False,
            diffuse=(0.55, 0.12, 0.75),
            specular=(0.2, 0.05, 0.3),
        )
    # The table top is the plane z=0 (planes are the cheapest collider, notably for flex cloth). Affinity bit 4:
    # the finger pads keep touching it while the towel's pinch rule masks their cloth contacts.
    # A body of its own, so a task can move the table top (geoms moved within their body would escape MuJoCo's
    # precomputed per-body bounding volumes).
    table = sub(world, "body", name="table_body", pos=(0, 0, 0))
    sub(
        table,
        "geom",
        name="table",
        type="plane",
        size=(1.0, 1.0, 0.05),
        material="tablecloth",
        friction=(1.0, 0.005, 0.0001),
        contype=1,
        conaffinity=5,
    )
    target = np.asarray(front_target, float)
    cam_pos = target + np.array([-0.55, 0.0, 0.45])
    sub(
        world,
        "camera",
        name="front",
        pos=cam_pos,
        xyaxes=look_at_xyaxes(cam_pos, target, np.array([0, -1.0, 0])),
        fovy=55,
    )
    return root
