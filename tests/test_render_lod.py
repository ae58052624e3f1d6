"""sim.render_lod: decimated visual meshes, downscaled textures, identical physics; the LOD guard."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from featurestore.errors import InputError
from sim.render_lod import LOD_REVISION, level_of_identity, lod_identity, recorded_identity


def _sphere(n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A UV sphere (radius 0.05) with a texcoord per vertex: 2*n*(n-1) faces."""
    theta, phi = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, n), indexing="ij")
    verts = 0.05 * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    uv = np.stack([phi / (2 * np.pi), theta / np.pi], -1).reshape(-1, 2)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts.reshape(-1, 3), faces, uv


def _scene(tmp_path: Path) -> str:
    """A free body with a dense textured visual sphere (density 500: it adds mass) and a collision box."""
    from PIL import Image

    from sim.render_lod import MeshData, write_msh

    verts, faces, uv = _sphere()
    write_msh(tmp_path / "ball.msh", MeshData(verts, faces, None, uv))
    pixels = (np.random.default_rng(0).random((1024, 1024, 3)) * 255).astype(np.uint8)
    Image.fromarray(pixels).save(tmp_path / "tex.png")
    return f"""<mujoco>
  <asset>
    <texture name="t" type="2d" file="{tmp_path / "tex.png"}"/>
    <material name="m" texture="t"/>
    <mesh name="ball_vis" file="{tmp_path / "ball.msh"}" scale="2 2 2"/>
  </asset>
  <worldbody>
    <geom type="plane" size="1 1 0.1"/>
    <body pos="0 0 0.3">
      <freejoint/>
      <geom type="mesh" mesh="ball_vis" material="m" density="500" contype="0" conaffinity="0" group="1"/>
      <geom type="box" size="0.05 0.04 0.03" pos="0.01 0 0" density="1000"/>
    </body>
  </worldbody>
</mujoco>"""


def test_render_lod_settings_are_validated():
    from sim.render_lod import LOD_LEVELS, RenderLod, lod_level

    assert lod_level("full").is_full and not lod_level("fast").is_full
    assert lod_level("fast").name == "fast" and RenderLod(mesh_max_faces=77).name.startswith("mesh_max")
    with pytest.raises(ValueError, match="unknown render LOD 'medium'"):
        lod_level("medium")
    with pytest.raises(ValueError, match="mesh_max_faces"):
        RenderLod(mesh_max_faces=2)
    with pytest.raises(ValueError, match="arm_max_faces needs mesh_max_faces"):
        RenderLod(arm_max_faces=100)
    fast = lod_level("fast")
    assert fast.max_faces("robot0_link3_vis") == fast.arm_max_faces < fast.max_faces("gripper0_finger_vis")
    from sim.envs import RenderConfig

    with pytest.raises(ValueError, match="unknown render LOD"):
        RenderConfig(lod="nope")
    assert RenderConfig().lod == "fast" and RenderConfig.libero_default().lod == "full"
    assert set(LOD_LEVELS) == {"full", "fast"}


def test_texture_factor_keeps_grid_cells_whole():
    from sim.render_lod import _texture_factor

    assert _texture_factor(4096, 4096, 512, (1, 1)) == 8
    assert _texture_factor(512, 512, 512, (1, 1)) == 1
    assert _texture_factor(512, 3072, 512, (1, 6)) == 8  # 6 cells of 512 -> 6 cells of 64
    assert _texture_factor(1270, 1270, 512, (1, 1)) == 2  # 1270 / 4 is not whole: back off to 2
    assert _texture_factor(300, 1800, 100, (1, 6)) == 4  # 32, 16, 8 leave 300-px cells broken; 4 gives 75


def test_decimate_keeps_shape_and_texcoords():
    from sim.render_lod import Surface, decimate

    verts, faces, uv = _sphere()
    out = decimate(Surface(verts, faces, uv[faces], flat=False), 500)
    assert len(out.faces) <= 500 and out.faces.max() < len(out.vertices)
    radius = np.linalg.norm(out.vertices, axis=1)
    assert np.abs(radius - 0.05).max() < 0.004  # still the sphere
    assert out.texcoords is not None and out.texcoords.shape == (len(out.vertices), 2)
    assert out.texcoords.min() >= -0.01 and out.texcoords.max() <= 1.01
    # Smooth shading survives: every normal points outwards, along the radius.
    assert out.normals is not None
    assert np.einsum("vk,vk->v", out.normals, out.vertices / radius[:, None]).min() > 0.9
    # Texture-aware: where the sphere's texture is continuous (away from the u = 0/1 seam and the poles),
    # a decimated vertex keeps the texcoord of the point it sits on.
    theta = np.arccos(np.clip(out.vertices[:, 2] / radius, -1, 1))
    phi = np.mod(np.arctan2(out.vertices[:, 1], out.vertices[:, 0]), 2 * np.pi)
    inner = (theta > 0.3) & (theta < np.pi - 0.3) & (phi > 0.3) & (phi < 2 * np.pi - 0.3)
    np.testing.assert_allclose(
        out.texcoords[inner], np.c_[phi / (2 * np.pi), theta / np.pi][inner], atol=0.02
    )


def test_crease_normals_keep_a_cube_sharp():
    from sim.render_lod import crease_normals

    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    normals = crease_normals(corners, faces)
    face = np.cross(corners[faces[:, 1]] - corners[faces[:, 0]], corners[faces[:, 2]] - corners[faces[:, 0]])
    np.testing.assert_allclose(normals, np.repeat(face[:, None], 3, axis=1), atol=1e-12)  # one per side


def test_lod_model_has_fewer_faces_and_identical_physics(tmp_path: Path):
    import mujoco

    from sim.render_lod import RenderLod, apply_lod, compile_with_lod

    xml = _scene(tmp_path)
    lod = RenderLod(mesh_max_faces=400, texture_max_size=128)
    full = mujoco.MjModel.from_xml_string(xml)
    fast = compile_with_lod(xml, lod)
    assert full.mesh_facenum[0] > 6900 and fast.mesh_facenum[0] <= 410  # MuJoCo drops the poles' slivers
    assert max(fast.tex_width[0], fast.tex_height[0]) == 128
    # Without the inertia copy the decimated visual mesh would change the body's mass.
    plain = mujoco.MjModel.from_xml_string(apply_lod(xml, full, lod, tmp_path / "cache"))
    assert not np.allclose(plain.body_mass, full.body_mass)
    np.testing.assert_array_equal(fast.body_mass, full.body_mass)
    np.testing.assert_array_equal(fast.body_inertia, full.body_inertia)
    # The visual mesh stays where it was (sub-mm: the decimated surface, recentred).
    df, dl = mujoco.MjData(full), mujoco.MjData(fast)
    mujoco.mj_forward(full, df)
    mujoco.mj_forward(fast, dl)
    np.testing.assert_allclose(dl.geom_xpos[1], df.geom_xpos[1], atol=1e-3)
    for _ in range(300):  # falls, lands on the box, bounces: the same trajectory bit for bit
        mujoco.mj_step(full, df)
        mujoco.mj_step(fast, dl)
    np.testing.assert_array_equal(dl.qpos, df.qpos)
    assert df.qpos[2] < 0.1  # it did fall


def test_lod_cache_is_reused(tmp_path: Path):
    import mujoco

    from sim.render_lod import RenderLod, apply_lod

    xml = _scene(tmp_path)
    full = mujoco.MjModel.from_xml_string(xml)
    cache = tmp_path / "cache"
    first = apply_lod(xml, full, RenderLod(mesh_max_faces=400, texture_max_size=128), cache)
    files = {p.name: p.stat().st_mtime_ns for p in cache.iterdir()}
    assert len(files) == 2 and not any(n.endswith(".tmp") for n in files)
    again = apply_lod(xml, full, RenderLod(mesh_max_faces=400, texture_max_size=128), cache)
    assert again == first and {p.name: p.stat().st_mtime_ns for p in cache.iterdir()} == files
    apply_lod(xml, full, RenderLod(mesh_max_faces=300), cache)  # another level: another entry
    assert len(list(cache.iterdir())) == 3


def test_demo_files_record_render_lod_and_mixes_are_refused(tiny_demo_dir: Path, tmp_path: Path):
    from test_demo_files import write_official_file

    from featurestore.schema import TaskInfo
    from pipeline.demos.sources import find_demo_files, open_demo_file
    from pipeline.demos.writer import GENERATION_ATTR
    from pipeline.source_tasks import SourceTask, render_lod_of
    from sim.envs import suite_tasks

    generated = find_demo_files(tiny_demo_dir, "libero_object")[suite_tasks("libero_object")[0].name]
    official = write_official_file(tmp_path / "official_demo.hdf5")
    assert open_demo_file(generated).render_lod == lod_identity("fast") == f"fast@{LOD_REVISION}"
    assert open_demo_file(official).render_lod == "full"
    info = TaskInfo(name="t", instruction="i", suite="libero_object", split="base")
    assert render_lod_of([SourceTask(info, generated)]) == lod_identity("fast")
    with pytest.raises(InputError, match="different levels of detail"):
        render_lod_of([SourceTask(info, generated), SourceTask(info, official)])
    # A file generated before revisions were recorded names only the level: revision 1, another LOD.
    legacy = shutil.copy(generated, tmp_path / "legacy_demo.hdf5")
    with h5py.File(legacy, "a") as f:
        generation = json.loads(f["data"].attrs[GENERATION_ATTR])
        del generation["render_lod"]
        f["data"].attrs[GENERATION_ATTR] = json.dumps(generation)
    assert open_demo_file(legacy).render_lod == "fast@1"
    with pytest.raises(InputError, match=r"fast@1 \(.*legacy_demo.hdf5\), fast@\d+ \("):
        render_lod_of([SourceTask(info, legacy), SourceTask(info, generated)])


def test_recorded_lod_identity_names_the_revision():
    assert lod_identity("full") == "full" and level_of_identity("full") == "full"
    assert recorded_identity("fast") == "fast@1" and recorded_identity(lod_identity("fast")) == lod_identity(
        "fast"
    )
    assert level_of_identity(lod_identity("fast")) == "fast"
    for old in ("fast", "fast@1"):  # frames of an older fast LOD are not today's
        with pytest.raises(InputError, match=r"revision 1 of 'fast'.*regenerate"):
            level_of_identity(old)
    with pytest.raises(InputError, match="unknown recorded render LOD 'medium'"):
        level_of_identity("medium")


@pytest.mark.sim
def test_real_scene_lod_same_states_fewer_triangles():
    """LIBERO-OBJECT task 0 at full and fast LOD: the same actions give the same states, bit for bit."""
    from sim.envs import EnvConfig, RenderConfig, make_env

    states, faces = {}, {}
    for lod in ("full", "fast"):
        with make_env("libero_object", 0, EnvConfig(render=RenderConfig(lod=lod))) as env:
            env.reset(3)
            rng = np.random.default_rng(0)
            trajectory = []
            for i in range(15):
                env.step(np.r_[rng.uniform(-0.6, 0.6, 6), 1.0 if i > 8 else -1.0])
                trajectory.append(env.sim_state())
            states[lod] = np.array(trajectory)
            visual = env.sim.model.geom_group[env.sim.model.geom_dataid >= 0] > 0
            faces[lod] = int(env.sim.model.mesh_facenum.sum()), bool(visual.any())
    np.testing.assert_array_equal(states["fast"], states["full"])
    assert faces["fast"][0] < faces["full"][0] / 2
