"""Privileged scene queries for scripted experts: object footprints, site boxes, end-effector pose."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Footprint:
    """An object's collision geometry seen from above: principal horizontal axes and vertical extent."""

    center: np.ndarray  # (2,) xy centre of the footprint
    axes: np.ndarray  # (2, 2) rows: unit long axis, unit short axis
    half_extents: np.ndarray  # (2,) half lengths along ``axes``
    z_min: float
    z_max: float

    @property
    def height(self) -> float:
        return self.z_max - self.z_min

    @property
    def is_round(self) -> bool:
        return bool(self.half_extents[1] > 0.8 * self.half_extents[0])

    @property
    def radius(self) -> float:
        return float(np.hypot(*self.half_extents)) if not self.is_round else float(self.half_extents[0])


def _model_data(env: Any) -> tuple[Any, Any]:
    return env.sim.model._model, env.sim.data._data


def body_id(env: Any, name: str) -> int:
    """MuJoCo body id of a LIBERO object or fixture."""
    ids = env.robosuite_env.obj_body_id
    if name not in ids:
        raise KeyError(f"no object or fixture {name!r} in the scene (have {sorted(ids)})")
    return int(ids[name])


def _subtree_collision_geoms(model: Any, root: int) -> list[int]:
    out = []
    for g in range(model.ngeom):
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue
        b = int(model.geom_bodyid[g])
        while b not in (0, root):
            b = int(model.body_parentid[b])
        if b == root:
            out.append(g)
    return out


def geom_corners(env: Any, geoms: list[int]) -> np.ndarray:
    """World-frame corners (8 per geom) of the geoms' local bounding boxes, [8G, 3]."""
    model, data = _model_data(env)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    pts = []
    for g in geoms:
        aabb = model.geom_aabb[g]
        local = aabb[:3] + signs * aabb[3:]
        pts.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
    return np.concatenate(pts, axis=0)


def footprint_of_points(pts: np.ndarray) -> Footprint:
    xy = pts[:, :2]
    mean = xy.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((xy - mean).T))
    axes = evecs[:, ::-1].T  # long axis first
    proj = (xy - mean) @ axes.T
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    center = mean + ((lo + hi) / 2) @ axes
    return Footprint(center, axes, (hi - lo) / 2, float(pts[:, 2].min()), float(pts[:, 2].max()))


def object_footprint(env: Any, name: str) -> Footprint:
    """Footprint of object/fixture ``name`` from its collision geoms (the whole body subtree)."""
    model, _ = _model_data(env)
    geoms = _subtree_collision_geoms(model, body_id(env, name))
    if not geoms:
        raise KeyError(f"object {name!r} has no collision geometry")
    return footprint_of_points(geom_corners(env, geoms))


def part_boxes(env: Any, name: str) -> list[np.ndarray]:
    """World corners [8, 3] of each collision geom of object/fixture ``name`` (its parts: a handle, a knob)."""
    model, _ = _model_data(env)
    return [geom_corners(env, [g]) for g in _subtree_collision_geoms(model, body_id(env, name))]


def site_box(env: Any, site: str) -> tuple[np.ndarray, np.ndarray]:
    """World position and half sizes of a MuJoCo site (a LIBERO region)."""
    import mujoco

    model, data = _model_data(env)
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise KeyError(f"no site {site!r} in the scene")
    return data.site_xpos[sid].copy(), model.site_size[sid].copy()


def support_top(env: Any, name: str, xy: np.ndarray) -> float | None:
    """Height of object/fixture ``name``'s collision surface straight under the point ``xy``: what an object
    dropped there lands on (a stove's burner, a cabinet's top, the bar of a wine rack's slot, not its taller
    sloped back). A downward ray, past geoms of other bodies; None where it meets none of ``name``'s, or where
    ``name`` is no body of the scene (LIBERO's table)."""
    if name not in env.robosuite_env.obj_body_id:
        return None
    model, _ = _model_data(env)
    own = set(_subtree_collision_geoms(model, body_id(env, name)))
    start = np.array([xy[0], xy[1], object_footprint(env, name).z_max + 0.05])
    hit = ray_hit(env, start, np.array([0.0, 0.0, -1.0]), lambda g: g in own)
    return None if hit is None else float(hit[2])


def ray_hit(
    env: Any, start: np.ndarray, direction: np.ndarray, accept: Callable[[int], bool], passes: int = 8
) -> np.ndarray | None:
    """The first point along the ray from ``start`` (unit ``direction``) where it meets a collision geom that
    ``accept`` takes (by geom id); the geoms it refuses are passed through, ``passes`` of them at most. None
    where it meets none."""
    import mujoco

    model, data = _model_data(env)
    geom = np.zeros(1, dtype=np.int32)
    collision_group = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # LIBERO's collision geoms: group 0
    start = np.asarray(start, dtype=np.float64)
    for _ in range(passes):  # each pass skips one refused geom
        dist = mujoco.mj_ray(model, data, start, direction, collision_group, 1, -1, geom)
        if dist < 0:
            return None
        hit = start + dist * direction
        if accept(int(geom[0])):
            return hit
        start = hit + 1e-4 * direction
    return None


def subtree_geoms(env: Any, name: str) -> set[int]:
    """Ids of the collision geoms of object/fixture ``name`` and the bodies under it."""
    model, _ = _model_data(env)
    return set(_subtree_collision_geoms(model, body_id(env, name)))


def body_pos(env: Any, name: str) -> np.ndarray:
    _, data = _model_data(env)
    return data.xpos[body_id(env, name)].copy()


def eef_pose(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """End-effector (grip site) position and quaternion (x, y, z, w)."""
    raw = env.raw_obs
    return np.asarray(raw["robot0_eef_pos"], dtype=np.float64), np.asarray(
        raw["robot0_eef_quat"], dtype=np.float64
    )


def scene_objects(env: Any) -> list[str]:
    """Names of the movable objects and fixtures other than the table/floor."""
    e = env.robosuite_env
    names = list(e.objects_dict) + [f for f in e.fixtures_dict if f not in ("main_table", "floor")]
    return [n for n in names if n in e.obj_body_id]


def robot_geoms(env: Any) -> set[int]:
    """Ids of the robot's and its gripper's collision geoms (bodies robosuite names ``robot0_``, ``gripper0_``)."""
    model, _ = _model_data(env)
    return {
        g
        for g in range(model.ngeom)
        if (model.geom_contype[g] or model.geom_conaffinity[g])
        and model.body(int(model.geom_bodyid[g])).name.startswith(("robot0_", "gripper0_"))
    }
