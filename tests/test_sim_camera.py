"""Ray-cast camera and scene cloud against MuJoCo's C ``mj_ray`` and numpy references."""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sfcrp_jax.config import CameraConfig
from sfcrp_jax.sim import camera as camlib
from sfcrp_jax.sim.cloud import frame_to_cloud, voxel_keys

# every geom type the scenes use; "shell" has a material and its own rgba (the rgba wins),
# "table" only a material; "helper" sits in group 4, which the camera does not see.
XML = """
<mujoco>
  <asset>
    <material name="wood" rgba="0.6 0.4 0.2 1"/>
    <material name="steel" rgba="0.7 0.7 0.8 1"/>
    <mesh name="hull" vertex="0 0 0.06  0.06 0 0  -0.06 0 0  0 0.06 0  0 -0.06 0  0 0 -0.04"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.05" rgba="0.3 0.3 0.3 1"/>
    <geom name="table" type="box" pos="0.5 0 0.1" size="0.25 0.3 0.1" material="wood"/>
    <geom name="ball" type="sphere" pos="0.45 0.16 0.26" size="0.06" rgba="1 0 0 1"/>
    <geom name="shell" type="capsule" pos="0.5 -0.16 0.24" size="0.04 0.08" euler="90 0 0"
          material="steel" rgba="0 1 0 1"/>
    <geom name="egg" type="ellipsoid" pos="0.4 -0.02 0.27" size="0.06 0.1 0.07" material="steel"
          contype="0" conaffinity="0"/>
    <geom name="helper" type="box" pos="0.75 0 0.45" size="0.1 0.1 0.1" group="4" rgba="1 1 0 1"/>
    <body name="obj" pos="0.6 0.05 0.27" euler="0 0 20">
      <freejoint/>
      <geom name="hull" type="mesh" mesh="hull" rgba="1 0 1 1"/>
    </body>
    <body name="robot" mocap="true" pos="0.55 -0.02 0.42" euler="0 10 30">
      <geom name="palm" type="box" size="0.03 0.06 0.015" group="3" rgba="0.2 0.2 0.2 1"/>
      <geom name="finger" type="capsule" fromto="0 0.05 0 0 0.05 -0.08" size="0.012" group="3"
            rgba="0.9 0.9 0.9 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>"""

CFG = CameraConfig(width=16, height=12, fovy=45.0, pos=(1.0, -0.1, 0.75), lookat=(0.5, 0.0, 0.22),
                   max_depth=1.1, depth_noise=0.01, workspace_min=(0.2, -0.4, 0.0),
                   workspace_max=(0.9, 0.4, 0.6), voxel_size=0.05)


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mx = mjx.put_model(m, impl="jax")
    dx = mjx.put_data(m, d, impl="jax")  # poses from the C mj_forward
    seg = np.asarray(m.geom_group) == 3
    cam = camlib.make_camera(CFG, m, seg_geoms=seg)
    render = jax.jit(camlib.render)
    frame = jax.tree.map(np.asarray, render(cam, mx, dx))
    return dict(m=m, d=d, mx=mx, dx=dx, cam=cam, seg=seg, render=render, frame=frame)


def c_rays(m, d, cam, geomgroup):
    """Per-pixel distance and geom id from the C ``mj_ray`` (float64)."""
    dist, geom = [], []
    gid = np.zeros(1, np.int32)
    for vec in np.asarray(cam.dirs, np.float64):
        dist.append(mujoco.mj_ray(m, d, np.asarray(cam.origin, np.float64), vec, geomgroup, 1, -1, gid))
        geom.append(gid[0])
    return np.array(dist), np.array(geom)


def test_pixel_rays_project_back_to_their_pixels():
    k = camlib.intrinsics(CFG.width, CFG.height, CFG.fovy)
    ext = camlib.look_at(CFG.pos, CFG.lookat)
    rot = ext[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    fwd = np.subtract(CFG.lookat, CFG.pos)
    np.testing.assert_allclose(rot[:, 2], fwd / np.linalg.norm(fwd), atol=1e-12)
    assert rot[2, 1] < 0  # image rows run downwards in the world
    dirs = camlib.pixel_rays(k, ext, CFG.width, CFG.height)
    pc = dirs @ rot  # camera coordinates
    np.testing.assert_allclose(pc[:, 2], 1.0, atol=1e-12)
    uv = (pc @ k.T)[:, :2]
    u, v = np.meshgrid(np.arange(CFG.width), np.arange(CFG.height))
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-9)
    # vertical field of view spans fovy between the outer pixel edges
    top = np.arctan(((-0.5 - k[1, 2]) / k[1, 1]))
    assert np.rad2deg(-2 * top) == pytest.approx(CFG.fovy)


def test_bad_camera_config_is_rejected(scene):
    m = scene["m"]
    with pytest.raises(ValueError, match="geomgroup"):
        camlib.make_camera(dataclasses.replace(CFG, geomgroup=(1, 1)), m, scene["seg"])
    with pytest.raises(ValueError, match="seg_geoms"):
        camlib.make_camera(CFG, m, seg_geoms=np.zeros(3, bool))
    with pytest.raises(ValueError, match="coincide"):
        camlib.look_at((0, 0, 1), (0, 0, 1))


def test_depth_and_geom_match_c_mj_ray(scene):
    m, d, cam, fr = scene["m"], scene["d"], scene["cam"], scene["frame"]
    group = np.asarray(CFG.geomgroup, np.uint8)
    dist, geom = c_rays(m, d, cam, group)
    valid = (geom >= 0) & (dist <= CFG.max_depth)
    # the scene exercises misses, hits beyond max_depth and every geom type
    assert (geom < 0).any() and ((geom >= 0) & ~valid).any()
    hit_types = set(m.geom_type[fr.geom[fr.valid]].tolist())
    assert hit_types >= {int(t) for t in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX,
                                          mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
                                          mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_MESH)}
    np.testing.assert_array_equal(fr.valid, valid)
    np.testing.assert_array_equal(fr.geom, np.where(valid, geom, -1))
    np.testing.assert_allclose(fr.depth, np.where(valid, dist, 0.0), atol=2e-5)
    # without the group mask C MuJoCo sees the helper box: the mask is what hides it
    _, geom_all = c_rays(m, d, cam, None)
    helper = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "helper")
    assert (geom_all == helper).any() and not (fr.geom == helper).any()


def test_point_attributes_follow_the_hit_geom(scene):
    m, d, cam, fr = scene["m"], scene["d"], scene["cam"], scene["frame"]
    v = fr.valid
    g = fr.geom[v]
    name = lambda i: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i)  # noqa: E731
    expect_rgb = {"table": (0.6, 0.4, 0.2), "egg": (0.7, 0.7, 0.8), "shell": (0, 1, 0)}
    for i in np.unique(g):
        want = expect_rgb.get(name(i), m.geom_rgba[i, :3])
        np.testing.assert_allclose(fr.rgb[v][g == i], np.broadcast_to(want, (np.sum(g == i), 3)),
                                   atol=1e-6, err_msg=name(i))
    np.testing.assert_array_equal(fr.seg, v & (fr.geom >= 0) & scene["seg"][np.maximum(fr.geom, 0)])
    assert fr.seg.any() and (v & ~fr.seg).any()
    np.testing.assert_array_equal(fr.body[v], m.geom_bodyid[g])
    xyz = np.asarray(cam.origin) + fr.depth[:, None] * np.asarray(cam.dirs)
    np.testing.assert_allclose(fr.xyz[v], xyz[v], atol=1e-5)
    b = fr.body[v]
    local = np.einsum("pji,pj->pi", d.xmat[b].reshape(-1, 3, 3), fr.xyz[v] - d.xpos[b])
    np.testing.assert_allclose(fr.local[v], local, atol=1e-5)
    for arr in (fr.depth, fr.rgb, fr.xyz, fr.local):
        assert not np.any(arr[~v])
    assert np.all(fr.body[~v] == -1) and np.all(fr.geom[~v] == -1) and not fr.seg[~v].any()


def test_depth_noise_needs_a_key_and_is_deterministic(scene):
    cam, render, fr = scene["cam"], scene["render"], scene["frame"]
    key = jax.random.key(3)
    a = jax.tree.map(np.asarray, render(cam, scene["mx"], scene["dx"], key))
    b = jax.tree.map(np.asarray, render(cam, scene["mx"], scene["dx"], key))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    v = fr.valid
    np.testing.assert_array_equal(a.valid, v)
    np.testing.assert_array_equal(a.geom, fr.geom)
    np.testing.assert_allclose(a.local, fr.local, atol=1e-6)  # tracks use the true surface point
    err = a.depth[v] - fr.depth[v]
    assert 0.6 * CFG.depth_noise < err.std() < 1.4 * CFG.depth_noise
    assert abs(err.mean()) < 3 * CFG.depth_noise / np.sqrt(v.sum())
    np.testing.assert_allclose(a.xyz[v], np.asarray(cam.origin) + a.depth[v, None] * np.asarray(cam.dirs)[v],
                               atol=1e-5)


@pytest.fixture(scope="module")
def batch(scene):
    """Two environments: the robot moved and the free object lifted in the second."""
    m = scene["m"]
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    d.mocap_pos[0] += [0.05, 0.1, -0.05]
    d.qpos[2] += 0.05
    mujoco.mj_forward(m, d)
    ds = [scene["dx"], mjx.put_data(m, d, impl="jax")]
    return jax.tree.map(lambda *x: jnp.stack(x), *ds), ds


def test_render_batch_matches_single_renders(scene, batch):
    cam, mx = scene["cam"], scene["mx"]
    db, ds = batch
    keys = jax.random.split(jax.random.key(0), 2)
    whole = jax.jit(camlib.render_batch, static_argnames="chunk")(cam, mx, db, keys)
    chunked = jax.jit(camlib.render_batch, static_argnames="chunk")(cam, mx, db, keys, chunk=1)
    for i in range(2):
        one = scene["render"](cam, mx, ds[i], keys[i])
        for x, y, z in zip(whole, chunked, one):
            np.testing.assert_allclose(x[i], z, atol=1e-6)
            np.testing.assert_allclose(y[i], z, atol=1e-6)
    assert not np.array_equal(whole.geom[0], whole.geom[1])


# ----------------------------------------------------------------------------- cloud
def cloud_ref(cam, fr):
    """First pixel of every occupied voxel, in voxel-key order (numpy)."""
    lo, hi = np.asarray(cam.workspace_min), np.asarray(cam.workspace_max)
    inside = fr.valid & np.all((fr.xyz >= lo) & (fr.xyz <= hi), axis=1)
    ijk = np.floor((fr.xyz - lo) / cam.voxel_size).astype(np.int64)
    keys = {}
    for p in np.flatnonzero(inside):
        keys.setdefault(tuple(ijk[p]), p)
    return np.array([keys[k] for k in sorted(keys)])


@pytest.fixture(scope="module")
def to_cloud():
    return jax.jit(frame_to_cloud, static_argnums=2)


def test_cloud_keeps_first_point_of_every_voxel(scene, to_cloud):
    cam, fr = scene["cam"], scene["frame"]
    ref = cloud_ref(cam, fr)
    lo, hi = np.asarray(cam.workspace_min), np.asarray(cam.workspace_max)
    assert 0 < len(ref) < (fr.valid & np.all((fr.xyz >= lo) & (fr.xyz <= hi), 1)).sum() < fr.valid.sum()
    n = 200
    c = jax.tree.map(np.asarray, to_cloud(cam, fr, n))
    assert c.points.shape == (n, 7) and c.local.shape == (n, 3)
    k = len(ref)
    np.testing.assert_array_equal(c.mask, np.arange(n) < k)
    np.testing.assert_allclose(c.points[:k], np.concatenate([fr.xyz, fr.rgb, fr.seg[:, None]], 1)[ref])
    np.testing.assert_array_equal(c.body[:k], fr.body[ref])
    np.testing.assert_allclose(c.local[:k], fr.local[ref])
    assert not c.points[k:].any() and not c.local[k:].any() and np.all(c.body[k:] == -1)
    assert c.points[:k, 6].any()  # robot points survive with their flag


def test_cloud_subsamples_distinct_voxels_when_over_n(scene, to_cloud):
    cam, fr = scene["cam"], scene["frame"]
    ref = cloud_ref(cam, fr)
    n = len(ref) // 3
    xyz_ref = {tuple(p) for p in fr.xyz[ref].round(6)}
    picks = []
    for key in (None, jax.random.key(0), jax.random.key(0), jax.random.key(1)):
        c = jax.tree.map(np.asarray, to_cloud(cam, fr, n, key))
        assert c.mask.all()
        got = [tuple(p) for p in c.points[:, :3].round(6)]
        assert len(set(got)) == n and set(got) <= xyz_ref
        vk = np.asarray(voxel_keys(cam, jnp.asarray(c.points[:, :3]), jnp.ones(n, bool)))
        assert np.all(np.diff(vk) > 0)  # one point per voxel, in voxel order
        picks.append(got)
    assert picks[1] == picks[2] and picks[1] != picks[3]
    # without a key the voxels are strided evenly over the voxel order
    c = jax.tree.map(np.asarray, to_cloud(cam, fr, n))
    idx = np.array([ref.tolist().index(np.flatnonzero((fr.xyz == p).all(1))[0])
                    for p in c.points[:, :3]])
    np.testing.assert_array_equal(idx, np.arange(n) * len(ref) // n)


# ----------------------------------------------------------------------------- real scenes
@pytest.mark.parametrize("embodiment,setting,bowl", [("robot", 0, "bowl"), ("human", 6, "bowl_tall")])
def test_pick_bowl_scene_depth_matches_c_mj_ray(embodiment, setting, bowl):
    from sfcrp_jax.config import SimConfig
    from sfcrp_jax.sim.embodiments import seg_geoms
    from sfcrp_jax.sim.scene import build_scene
    from sfcrp_jax.sim.tasks import get_task

    sim = SimConfig()
    scene = build_scene("pick_bowl", embodiment, sim)
    m = scene.mj_model
    task = get_task("pick_bowl")
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(task.reset_qpos(jax.random.key(setting), setting, jnp.asarray(m.qpos0),
                                           task.bind(scene), sim))
    mujoco.mj_kinematics(m, d)
    d.mocap_pos[0] = d.xpos[scene.body(bowl)] + [0.0, 0.0, 0.08]  # effector above the bowl
    mujoco.mj_kinematics(m, d)
    cfg = dataclasses.replace(sim.camera, width=32, height=24)
    cam = camlib.make_camera(cfg, m)
    fr = jax.tree.map(np.asarray, jax.jit(camlib.render)(cam, mjx.put_model(m, impl="jax"),
                                                         mjx.put_data(m, d, impl="jax")))
    dist, geom = c_rays(m, d, cam, np.asarray(cfg.geomgroup, np.uint8))
    valid = (geom >= 0) & (dist <= cfg.max_depth)
    np.testing.assert_array_equal(fr.valid, valid)
    np.testing.assert_array_equal(fr.geom, np.where(valid, geom, -1))
    np.testing.assert_allclose(fr.depth, np.where(valid, dist, 0.0), atol=2e-5)
    seg = seg_geoms(m)
    np.testing.assert_array_equal(fr.seg, valid & seg[np.maximum(geom, 0)])
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in m.geom_bodyid[geom[valid]]}
    assert fr.seg.any() and {"world", bowl} <= names, names
