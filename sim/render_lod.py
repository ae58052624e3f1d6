"""Render level of detail: decimated visual meshes and downscaled textures for 128 px offscreen frames.

A LIBERO scene draws ~300k triangles into 16k pixels, and render time is linear in triangles. This module
rewrites a scene's MJCF before it is compiled:

- every mesh asset whose geoms are all visual-only (``contype = conaffinity = 0``) and that has more than
  ``RenderLod.mesh_max_faces`` faces is replaced by a copy decimated with MeshLab's texture-aware quadric
  edge collapse (``pymeshlab``), written once to an on-disk cache keyed by the source file's hash, its scale
  and the LOD settings;
- every file texture larger than ``RenderLod.texture_max_size`` is replaced by a downscaled PNG (same cache).

Physics is untouched: collision geoms keep their meshes, and because visual meshes with a density add mass
and inertia to their body, the compiled model's body inertial parameters are copied from the full-detail
model, so the same actions give the same states (``tests/test_render_lod.py``).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from featurestore.errors import InputError

log = logging.getLogger(__name__)

#: Bump when the decimation or the file format changes, so stale cache entries are never reused.
LOD_CACHE_VERSION = 9

#: Where decimated meshes and downscaled textures are kept (override with ``MLR_IFA_CACHE``).
DEFAULT_CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mlr_ifa" / "render_lod"


@dataclass(frozen=True)
class RenderLod:
    """Level of detail of visual assets; ``None`` keeps an asset kind at full detail."""

    mesh_max_faces: int | None = None
    texture_max_size: int | None = None
    # A lower budget for the arm's links (meshes named ``robot0_*``; the gripper's are ``gripper0_*`` and
    # keep ``mesh_max_faces``): large, smooth, untextured, ~40 of the scene's ~60 meshes. None: mesh_max_faces.
    arm_max_faces: int | None = None

    def __post_init__(self) -> None:
        for name in ("mesh_max_faces", "arm_max_faces"):
            value = getattr(self, name)
            if value is not None and value < 4:
                raise InputError(f"RenderLod.{name} must be >= 4 or None, got {value}")
        if self.arm_max_faces is not None and self.mesh_max_faces is None:
            raise InputError(
                "RenderLod.arm_max_faces needs mesh_max_faces (the arm is decimated with the rest)"
            )
        if self.texture_max_size is not None and self.texture_max_size < 8:
            raise InputError(f"RenderLod.texture_max_size must be >= 8 or None, got {self.texture_max_size}")

    @property
    def is_full(self) -> bool:
        return self.mesh_max_faces is None and self.texture_max_size is None

    @property
    def name(self) -> str:
        """``full`` or ``fast`` for the two named levels, else a description of the settings."""
        for name, lod in LOD_LEVELS.items():
            if lod == self:
                return name
        return (
            f"mesh_max_faces={self.mesh_max_faces},arm_max_faces={self.arm_max_faces},"
            f"texture_max_size={self.texture_max_size}"
        )

    def max_faces(self, mesh: str) -> int | None:
        """The face budget of mesh asset ``mesh`` (None: kept as shipped)."""
        if self.arm_max_faces is not None and mesh.startswith("robot0_"):
            return self.arm_max_faces
        return self.mesh_max_faces


#: Named levels. ``full``: the assets as shipped (how LIBERO's official files were rendered).
LOD_LEVELS: dict[str, RenderLod] = {
    "full": RenderLod(),
    "fast": RenderLod(mesh_max_faces=1500, texture_max_size=512, arm_max_faces=400),
}


#: Revision of what the named levels other than ``full`` build. Artefacts record ``lod_identity``, so frames
#: made by an older revision are never taken for today's (revision 1: decimation without texture awareness).
LOD_REVISION = 2


def lod_identity(name: str) -> str:
    """What demo files, stores and checkpoints record for frames rendered at level ``name``: ``full`` (the
    assets as shipped, which never change) or ``fast@2`` (the level and its revision)."""
    lod_level(name)
    return name if name == "full" else f"{name}@{LOD_REVISION}"


def recorded_identity(recorded: str) -> str:
    """A recorded LOD as an identity: a bare level name other than ``full`` (written before revisions were
    recorded) is revision 1."""
    return recorded if "@" in recorded or recorded == "full" else f"{recorded}@1"


def level_of_identity(recorded: str) -> str:
    """The level to render at for frames recorded as ``recorded`` (an ``lod_identity``); frames of an older
    revision are refused (a bare ``fast`` is revision 1, recorded before revisions were)."""
    identity = recorded_identity(recorded)
    name, _, revision = identity.partition("@")
    if name in LOD_LEVELS and lod_identity(name) == identity:
        return name
    if name in LOD_LEVELS:
        raise InputError(
            f"frames rendered at render LOD {identity!r}, revision {revision} of {name!r}; this version "
            f"renders {lod_identity(name)!r}: regenerate the demonstrations, or pass --render-lod to evaluate "
            "at another level knowingly"
        )
    raise InputError(f"unknown recorded render LOD {recorded!r}; expected one of {', '.join(LOD_LEVELS)}")


def lod_level(name: str) -> RenderLod:
    try:
        return LOD_LEVELS[name]
    except KeyError:
        raise InputError(f"unknown render LOD {name!r}; expected one of {', '.join(LOD_LEVELS)}") from None


def cache_dir() -> Path:
    env = os.environ.get("MLR_IFA_CACHE")
    return Path(env) / "render_lod" if env else DEFAULT_CACHE_DIR


# -- meshes ------------------------------------------------------------------------------------------------
def _source_key(path: Path, *parts: object) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    h.update(repr((LOD_CACHE_VERSION, *parts)).encode())
    return h.hexdigest()[:24]


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class MeshData:
    """A triangle mesh with optional per-vertex normals and texcoords (MSH's layout)."""

    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    normals: np.ndarray | None = None  # [V, 3]
    texcoords: np.ndarray | None = None  # [V, 2]


@dataclass
class Surface:
    """A mesh as one connected surface for the decimator: vertices welded by position, the texture
    coordinates kept per face corner (a seam is then two corners of one vertex, not a cut in the surface)."""

    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    corner_uv: np.ndarray | None  # [F, 3, 2]
    flat: bool  # shaded with its face normals (MuJoCo's own when a file has none)


def mesh_surface(model: object, mesh_id: int) -> Surface:
    """A compiled mesh as a ``Surface`` in the asset's scaled frame.

    MuJoCo recentres and rotates a mesh into its inertial frame at compile time; ``mesh_pos``/``mesh_quat``
    undo that, so the written mesh compiles back to the same place.
    """
    m = model
    va, nv = m.mesh_vertadr[mesh_id], m.mesh_vertnum[mesh_id]
    fa, nf = m.mesh_faceadr[mesh_id], m.mesh_facenum[mesh_id]
    rot = _quat_to_mat(m.mesh_quat[mesh_id])
    vert = np.asarray(m.mesh_vert[va : va + nv], dtype=np.float64) @ rot.T + np.asarray(m.mesh_pos[mesh_id])
    face = np.asarray(m.mesh_face[fa : fa + nf], dtype=np.int64)
    na, nn = m.mesh_normaladr[mesh_id], m.mesh_normalnum[mesh_id]
    normal = np.asarray(m.mesh_normal[na : na + nn], dtype=np.float64) @ rot.T
    corner_normals = normal[np.asarray(m.mesh_facenormal[fa : fa + nf], dtype=np.int64)]  # [F, 3, 3]
    flat = bool(np.mean(np.einsum("fk,fck->fc", face_normals(vert, face), corner_normals) > 0.999) > 0.99)
    corner_uv = None
    ta, nt = m.mesh_texcoordadr[mesh_id], m.mesh_texcoordnum[mesh_id]
    if ta >= 0 and nt > 0:
        uv = np.asarray(m.mesh_texcoord[ta : ta + nt], dtype=np.float64)
        corner_uv = uv[np.asarray(m.mesh_facetexcoord[fa : fa + nf], dtype=np.int64)]
    return Surface(vert, face, corner_uv, flat)


def face_normals(vertices: np.ndarray, faces: np.ndarray, unit: bool = True) -> np.ndarray:
    """Per-face normals (``unit=False``: scaled by twice the face area)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15) if unit else n


def crease_normals(vertices: np.ndarray, faces: np.ndarray, crease_deg: float = 40.0) -> np.ndarray:
    """Per-corner normals [F, 3, 3]: the area-weighted mean of the normals of the faces around the corner's
    vertex that lie within ``crease_deg`` of the corner's own face, so curved surfaces shade smoothly and
    sharp edges stay sharp."""
    weighted = face_normals(vertices, faces, unit=False)
    unit = face_normals(vertices, faces)
    corner_vertex = faces.reshape(-1)
    corner_face = np.repeat(np.arange(len(faces)), 3)
    # Every (corner, face sharing the corner's vertex) pair, through the faces sorted by vertex.
    order = np.argsort(corner_vertex, kind="stable")
    starts = np.searchsorted(corner_vertex[order], np.arange(len(vertices)))
    counts = np.bincount(corner_vertex, minlength=len(vertices))
    reps = counts[corner_vertex]
    pair_corner = np.repeat(np.arange(len(corner_vertex)), reps)
    offsets = np.arange(len(pair_corner)) - np.repeat(np.cumsum(reps) - reps, reps)
    pair_face = corner_face[order[starts[corner_vertex[pair_corner]] + offsets]]
    agrees = np.einsum("pk,pk->p", unit[corner_face[pair_corner]], unit[pair_face]) >= np.cos(
        np.deg2rad(crease_deg)
    )
    out = np.zeros((len(corner_vertex), 3))
    np.add.at(out, pair_corner[agrees], weighted[pair_face[agrees]])
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-15)
    return out.reshape(-1, 3, 3)


def decimate(surface: Surface, max_faces: int) -> MeshData:
    """Quadric edge-collapse decimation (MeshLab's, through ``pymeshlab``) to at most ``max_faces`` faces.

    A textured surface goes through MeshLab's texture-aware variant, which weighs each collapse by the
    texture-coordinate error as well as the geometric one and keeps every face corner's coordinate, so
    seams stay where they were. The result's normals are recomputed with a crease angle (none for a
    flat-shaded mesh: MuJoCo recomputes those the same way), and vertices are split wherever their
    corners differ in normal or texcoord (MSH stores attributes per vertex).
    """
    import pymeshlab

    faces = surface.faces.astype(np.int32)
    meshes = pymeshlab.MeshSet()
    if surface.corner_uv is None:
        meshes.add_mesh(pymeshlab.Mesh(vertex_matrix=surface.vertices, face_matrix=faces))
    else:
        # pymeshlab takes per-wedge texcoords only from a mesh whose faces name a texture; per-vertex ones,
        # transferred, do: so split the vertices at the seams, transfer, and weld them back.
        corners = np.concatenate([surface.vertices[surface.faces], surface.corner_uv], axis=2).reshape(-1, 5)
        unique, inverse = np.unique(corners, axis=0, return_inverse=True)
        meshes.add_mesh(
            pymeshlab.Mesh(
                vertex_matrix=unique[:, :3],
                face_matrix=inverse.reshape(-1, 3).astype(np.int32),
                v_tex_coords_matrix=unique[:, 3:],
            )
        )
        meshes.compute_texcoord_transfer_vertex_to_wedge()
    meshes.meshing_merge_close_vertices(threshold=pymeshlab.PureValue(1e-9))
    meshes.meshing_remove_null_faces()
    decimation = dict(targetfacenum=max_faces, preservenormal=True, qualitythr=0.3)
    if surface.corner_uv is None:
        meshes.meshing_decimation_quadric_edge_collapse(**decimation)
    else:
        meshes.meshing_decimation_quadric_edge_collapse_with_texture(**decimation)
    meshes.meshing_remove_unreferenced_vertices()
    out = meshes.current_mesh()
    vertices, faces = out.vertex_matrix(), out.face_matrix().astype(np.int64)
    parts = [vertices[faces]]  # [F, 3, 3]
    if not surface.flat:
        parts.append(np.round(crease_normals(vertices, faces), 5))
    if surface.corner_uv is not None:
        parts.append(out.wedge_tex_coord_matrix().reshape(-1, 3, 2))
    unique, inverse = np.unique(
        np.concatenate(parts, axis=2).reshape(len(faces) * 3, -1), axis=0, return_inverse=True
    )
    normals = None
    if not surface.flat:
        normals = unique[:, 3:6] / np.maximum(np.linalg.norm(unique[:, 3:6], axis=1, keepdims=True), 1e-12)
    texcoords = unique[:, -2:] if surface.corner_uv is not None else None
    return MeshData(unique[:, :3], inverse.reshape(-1, 3), normals, texcoords)


def write_msh(path: Path, mesh: MeshData) -> None:
    """MuJoCo's binary MSH format: int32 counts (vertices, normals, texcoords, faces), then float32
    vertices, normals, texcoords and int32 faces. Written to a temporary name and renamed, so a cache entry
    is never half-written."""
    blocks = [b for b in (mesh.vertices, mesh.normals, mesh.texcoords) if b is not None]
    header = [len(mesh.vertices), 0 if mesh.normals is None else len(mesh.normals)]
    header += [0 if mesh.texcoords is None else len(mesh.texcoords), len(mesh.faces)]
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(np.array(header, dtype=np.int32).tobytes())
        for block in blocks:
            f.write(np.asarray(block, dtype=np.float32).tobytes())
        f.write(np.asarray(mesh.faces, dtype=np.int32).tobytes())
    os.replace(tmp, path)


# -- textures ----------------------------------------------------------------------------------------------
def _texture_factor(width: int, height: int, max_size: int, grid: tuple[int, int]) -> int:
    """The power-of-two downscale that brings the larger side to <= max_size and keeps grid cells whole."""
    factor = 2 ** max(0, math.ceil(math.log2(max(width, height) / max_size)))
    cols, rows = grid
    while factor > 1 and ((width // cols) % factor or (height // rows) % factor):
        factor //= 2
    return factor


def downscaled_texture(source: Path, max_size: int, grid: tuple[int, int], out_dir: Path) -> Path | None:
    """A cached downscaled copy of ``source``, or None when it is already small enough."""
    from PIL import Image

    with Image.open(source) as image:
        width, height = image.size
        factor = _texture_factor(width, height, max_size, grid)
        if factor == 1:
            return None
        target = out_dir / f"{source.stem}-{_source_key(source, max_size, grid)}.png"
        if not target.exists():
            small = image.convert("RGBA" if "A" in image.getbands() else "RGB").resize(
                (max(1, round(width / factor)), max(1, round(height / factor))), Image.Resampling.LANCZOS
            )
            tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp.png")
            small.save(tmp)
            os.replace(tmp, target)
    return target


# -- the XML rewrite ---------------------------------------------------------------------------------------
def _visual_only_meshes(root: ET.Element) -> set[str]:
    users: dict[str, list[ET.Element]] = {}
    for geom in root.iter("geom"):
        if geom.get("mesh"):
            users.setdefault(geom.get("mesh", ""), []).append(geom)
    return {
        name
        for name, geoms in users.items()
        if all(g.get("contype") == "0" and g.get("conaffinity") == "0" for g in geoms)
    }


def apply_lod(xml: str, full_model: object, lod: RenderLod, out_dir: Path | None = None) -> str:
    """``xml`` with its large visual-only meshes and textures replaced by cached low-detail copies.

    ``full_model`` is the compiled full-detail model (its mesh data is what gets decimated on a cache miss).
    """
    import mujoco

    if lod.is_full:
        return xml
    out_dir = out_dir or cache_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    root = ET.fromstring(xml)
    replaced = {"meshes": 0, "textures": 0, "faces_before": 0, "faces_after": 0}
    if lod.mesh_max_faces is not None:
        visual = _visual_only_meshes(root)
        for mesh in root.iter("mesh"):
            name, file = mesh.get("name", ""), mesh.get("file")
            if name not in visual or file is None:
                continue
            mesh_id = mujoco.mj_name2id(full_model, mujoco.mjtObj.mjOBJ_MESH, name)
            nf = int(full_model.mesh_facenum[mesh_id])
            budget = lod.max_faces(name)
            if budget is None or nf <= budget:
                continue
            scale = mesh.get("scale", "1 1 1")
            target = out_dir / f"{Path(file).stem}-{_source_key(Path(file), scale, budget)}.msh"
            if not target.exists():
                write_msh(target, decimate(mesh_surface(full_model, mesh_id), budget))
            mesh.set("file", str(target))
            mesh.attrib.pop("scale", None)  # the decimated vertices are already scaled
            replaced["meshes"] += 1
            replaced["faces_before"] += nf
            with open(target, "rb") as f:  # the face count is the MSH header's 4th int32
                replaced["faces_after"] += int(np.frombuffer(f.read(16), dtype=np.int32)[3])
    if lod.texture_max_size is not None:
        for texture in root.iter("texture"):
            file = texture.get("file")
            if file is None:
                continue
            grid = tuple(int(v) for v in texture.get("gridsize", "1 1").split())
            small = downscaled_texture(Path(file), lod.texture_max_size, (grid[1], grid[0]), out_dir)
            if small is not None:
                texture.set("file", str(small))
                replaced["textures"] += 1
    log.info("render LOD %s: %s", lod.name, replaced)
    return ET.tostring(root, encoding="unicode")


def copy_inertia(source: object, target: object) -> None:
    """Give ``target`` the body inertial parameters of ``source`` and recompute the derived constants."""
    import mujoco

    for name in ("body_mass", "body_inertia", "body_ipos", "body_iquat"):
        getattr(target, name)[:] = getattr(source, name)
    mujoco.mj_setConst(target, mujoco.MjData(target))


def compile_with_lod(xml: str, lod: RenderLod) -> object:
    """The MjModel of ``xml`` rendered at ``lod``, with the full-detail model's physics."""
    import mujoco

    full = mujoco.MjModel.from_xml_string(xml)
    if lod.is_full:
        return full
    model = mujoco.MjModel.from_xml_string(apply_lod(xml, full, lod))
    copy_inertia(full, model)
    return model


@contextlib.contextmanager
def robosuite_lod(lod: RenderLod) -> Iterator[None]:
    """While active, robosuite environments compile their scenes at ``lod`` (robosuite 1.4 has no hook that
    runs before the first compile inside ``__init__``, so its ``MjSim`` factory is swapped for the block)."""
    from sim.runtime import prepare_simulator

    prepare_simulator()
    import robosuite.environments.base as base
    from robosuite.utils.binding_utils import MjSim

    if lod.is_full:
        yield
        return

    class _LodSim(MjSim):
        @classmethod
        def from_xml_string(cls, xml: str) -> MjSim:
            return MjSim(compile_with_lod(xml, lod))

    original = base.MjSim
    base.MjSim = _LodSim
    try:
        yield
    finally:
        base.MjSim = original
