"""Render level of detail: decimated visual meshes and downscaled textures for 128 px offscreen frames.

A LIBERO scene draws ~300k triangles into 16k pixels, and render time is linear in triangles. This module
rewrites a scene's MJCF before it is compiled:

- every mesh asset whose geoms are all visual-only (``contype = conaffinity = 0``) and that has more than
  ``RenderLod.mesh_max_faces`` faces is replaced by a quadric-decimated copy (``fast-simplification``),
  written once to an on-disk cache keyed by the source file's hash, its scale and the LOD settings;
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
LOD_CACHE_VERSION = 8

#: Where decimated meshes and downscaled textures are kept (override with ``MLR_IFA_CACHE``).
DEFAULT_CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mlr_ifa" / "render_lod"


@dataclass(frozen=True)
class RenderLod:
    """Level of detail of visual assets; ``None`` keeps an asset kind at full detail."""

    mesh_max_faces: int | None = None
    texture_max_size: int | None = None

    def __post_init__(self) -> None:
        if self.mesh_max_faces is not None and self.mesh_max_faces < 4:
            raise InputError(f"RenderLod.mesh_max_faces must be >= 4 or None, got {self.mesh_max_faces}")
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
        return f"mesh_max_faces={self.mesh_max_faces},texture_max_size={self.texture_max_size}"


#: Named levels. ``full``: the assets as shipped (how LIBERO's official files were rendered).
LOD_LEVELS: dict[str, RenderLod] = {
    "full": RenderLod(),
    "fast": RenderLod(mesh_max_faces=1500, texture_max_size=512),
}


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

    def attributes(self) -> np.ndarray:
        return np.concatenate(
            [a for a in (self.normals, self.texcoords) if a is not None]
            or [np.zeros((len(self.vertices), 0))],
            axis=1,
        )

    def with_attributes(self, vertices: np.ndarray, faces: np.ndarray, attributes: np.ndarray) -> MeshData:
        nn = 0 if self.normals is None else 3
        normals = attributes[:, :nn] if nn else None
        if normals is not None:
            normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        texcoords = attributes[:, nn : nn + 2] if self.texcoords is not None else None
        return MeshData(vertices, faces, normals, texcoords)


def mesh_data(model: object, mesh_id: int) -> MeshData:
    """A compiled mesh's corners welded into a connected surface, in the asset's scaled frame.

    MuJoCo recentres and rotates a mesh into its inertial frame at compile time; ``mesh_pos``/``mesh_quat``
    undo that, so the written mesh compiles back to the same place. Corners are welded where position,
    texcoord and normal agree, so texture seams and sharp edges stay. Meshes whose normals are the flat face
    normals (MuJoCo's own, when a file has none) keep no normals, and MuJoCo recomputes them the same way.
    """
    m = model
    va, nv = m.mesh_vertadr[mesh_id], m.mesh_vertnum[mesh_id]
    fa, nf = m.mesh_faceadr[mesh_id], m.mesh_facenum[mesh_id]
    rot = _quat_to_mat(m.mesh_quat[mesh_id])
    vert = np.asarray(m.mesh_vert[va : va + nv], dtype=np.float64) @ rot.T + np.asarray(m.mesh_pos[mesh_id])
    face = np.asarray(m.mesh_face[fa : fa + nf], dtype=np.int64)
    corners = {"pos": vert[face].reshape(-1, 3)}
    na, nn = m.mesh_normaladr[mesh_id], m.mesh_normalnum[mesh_id]
    normal = np.asarray(m.mesh_normal[na : na + nn], dtype=np.float64) @ rot.T
    corner_normals = normal[np.asarray(m.mesh_facenormal[fa : fa + nf], dtype=np.int64)]  # [F, 3, 3]
    tri = vert[face]
    face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_normal /= np.maximum(np.linalg.norm(face_normal, axis=1, keepdims=True), 1e-12)
    flat = np.mean(np.einsum("fk,fck->fc", face_normal, corner_normals) > 0.999) > 0.99
    if not flat:
        # Rounded for the weld (smooth normals differ in the last bits between a vertex's corners); the
        # welded vertex gets its corners' mean normal below.
        corners["normal"] = np.round(corner_normals.reshape(-1, 3), 2)
    ta, nt = m.mesh_texcoordadr[mesh_id], m.mesh_texcoordnum[mesh_id]
    if ta >= 0 and nt > 0:
        uv = np.asarray(m.mesh_texcoord[ta : ta + nt], dtype=np.float64)
        corners["uv"] = uv[np.asarray(m.mesh_facetexcoord[fa : fa + nf], dtype=np.int64)].reshape(-1, 2)
    unique, inverse = np.unique(np.concatenate(list(corners.values()), axis=1), axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3)
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    normals = None
    if "normal" in corners:
        normals = np.zeros((len(unique), 3))
        np.add.at(normals, inverse, corner_normals.reshape(-1, 3))
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    nn = 0 if normals is None else 3
    return MeshData(unique[:, :3], faces, normals, unique[:, 3 + nn : 5 + nn] if "uv" in corners else None)


def decimate(mesh: MeshData, max_faces: int, neighbours: int = 8) -> MeshData:
    """Quadric decimation to about ``max_faces`` faces. Each new vertex takes the normal and texcoord of the
    nearest original vertex, among its ``neighbours`` nearest, whose normal agrees with the new faces around
    it (so a vertex on one wall of a thin shell never gets the other wall's normal)."""
    import fast_simplification
    from scipy.spatial import cKDTree

    points, tris = fast_simplification.simplify(mesh.vertices, mesh.faces, target_count=max_faces)
    points, tris = np.asarray(points, dtype=np.float64), np.asarray(tris, dtype=np.int64)
    attributes = mesh.attributes()
    k = min(neighbours, len(mesh.vertices))
    _, near = cKDTree(mesh.vertices).query(points, k=k)
    near = near.reshape(len(points), k)
    choice = near[:, 0]
    if mesh.normals is not None:
        corner = points[tris]
        side = np.zeros((len(points), 3))
        for c in range(3):  # area-weighted normal of the new faces at each vertex
            np.add.at(side, tris[:, c], np.cross(corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0]))
        agrees = np.einsum("vkd,vd->vk", mesh.normals[near], side) > 0
        first = np.where(agrees.any(axis=1), agrees.argmax(axis=1), 0)
        choice = near[np.arange(len(points)), first]
    return mesh.with_attributes(points, tris, attributes[choice])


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
            if nf <= lod.mesh_max_faces:
                continue
            scale = mesh.get("scale", "1 1 1")
            target = out_dir / f"{Path(file).stem}-{_source_key(Path(file), scale, lod.mesh_max_faces)}.msh"
            if not target.exists():
                write_msh(target, decimate(mesh_data(full_model, mesh_id), lod.mesh_max_faces))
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
