"""Ground-truth tracks: rigid carrying against numpy, visibility against C ``mj_ray``."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sfcrp_jax.config import CameraConfig
from sfcrp_jax.sim import camera as camlib
from sfcrp_jax.sim import tracks as tr
from sfcrp_jax.sim.cloud import Cloud, episode_clouds, frame_to_cloud

XML = """
<mujoco>
  <asset><material name="grey" rgba="0.5 0.5 0.55 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.05" material="grey"/>
    <body name="wall" pos="0.3 0.25 0.1"><geom type="box" size="0.05 0.1 0.1" rgba="0 0 1 1"/></body>
    <body name="obj" pos="0.5 0 0.1">
      <freejoint/>
      <geom type="box" size="0.08 0.06 0.05" rgba="1 0 0 1"/>
      <geom type="sphere" pos="0 0 0.07" size="0.04" rgba="1 0.5 0 1"/>
    </body>
    <body name="occluder" mocap="true" pos="0 3 0.3">
      <geom type="box" size="0.12 0.2 0.12" rgba="0 1 0 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>"""

CFG = CameraConfig(width=16, height=12, fovy=30.0, pos=(1.0, -0.1, 0.75), lookat=(0.55, 0.03, 0.15),
                   workspace_min=(-0.2, -0.6, -0.01), workspace_max=(1.0, 0.6, 0.6),
                   voxel_size=0.002, visibility_tol=0.005, n_query_frames=3)
T, N_POINTS, N_TRACKS = 6, 256, 90
OCCLUDED = (2, 3)  # frames with the occluder between the camera and the object


def poses():
    """Per frame: free-joint qpos (7,) of the object (moving and turning) and occluder position."""
    out = []
    for t in range(T):
        quat = np.zeros(4)
        mujoco.mju_euler2Quat(quat, [0.3 * t, 0.0, 0.5 * t], "xyz")
        pos = [0.5 + 0.02 * t, 0.03 * t, 0.1 + 0.03 * t]
        occ = [0.75, -0.05, 0.45] if t in OCCLUDED else [0.0, 3.0, 0.3]
        out.append((np.concatenate([pos, quat]), np.array(occ)))
    return out


@pytest.fixture(scope="module")
def episode():
    m = mujoco.MjModel.from_xml_string(XML)
    datas, rec = [], {k: [] for k in ("xpos", "xquat", "xmat", "geom_xpos", "geom_xmat")}
    for qpos, occ in poses():
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        d.mocap_pos[0] = occ
        mujoco.mj_kinematics(m, d)
        datas.append(d)
        for k in rec:
            rec[k].append(getattr(d, k).copy())
    rec = {k: np.stack(v).astype(np.float32) for k, v in rec.items()}
    rec["xmat"] = rec["xmat"].reshape(T, -1, 3, 3)
    rec["geom_xmat"] = rec["geom_xmat"].reshape(T, -1, 3, 3)
    mx = mjx.put_model(m, impl="jax")
    d0 = mjx.make_data(m, impl="jax")
    cam = camlib.make_camera(CFG, m, seg_geoms=np.zeros(m.ngeom, bool))

    @jax.jit
    def run(key, gx, gm, xp, xq):
        clouds = episode_clouds(cam, mx, d0, gx, gm, xp, xq, N_POINTS)
        out = tr.episode_tracks(key, cam, mx, d0, clouds, xp, xq, gx, gm, N_TRACKS,
                                CFG.n_query_frames, CFG.visibility_tol)
        return clouds, out

    args = [jnp.asarray(rec[k]) for k in ("geom_xpos", "geom_xmat", "xpos", "xquat")]
    clouds, out = jax.tree.map(np.asarray, run(jax.random.key(0), *args))
    return dict(m=m, datas=datas, rec=rec, cam=cam, clouds=clouds, out=out, run=run, args=args)


def test_episode_clouds_render_each_recorded_frame(episode):
    m, datas, cam, clouds = episode["m"], episode["datas"], episode["cam"], episode["clouds"]
    render = jax.jit(lambda d: frame_to_cloud(cam, camlib.render(cam, mx, d), N_POINTS))
    mx = mjx.put_model(m, impl="jax")
    for t in (0, 3):
        want = jax.tree.map(np.asarray, render(mjx.put_data(m, datas[t], impl="jax")))
        for x, y in zip(want, jax.tree.map(lambda a: a[t], clouds)):
            np.testing.assert_allclose(x, y, atol=1e-5)


def test_query_frames_and_sampling(episode):
    out, clouds = episode["out"], episode["clouds"]
    q = tr.query_frames(T, CFG.n_query_frames)
    np.testing.assert_array_equal(q, [0, 2, 4])
    np.testing.assert_array_equal(out.query_frame, np.repeat(q, N_TRACKS // len(q)))
    assert out.tracks.shape == (N_TRACKS, T, 3) and out.visible.shape == (N_TRACKS, T)
    assert np.all(out.body >= 0)
    for i in range(N_TRACKS):  # each track starts on a point of its query frame's cloud
        f = out.query_frame[i]
        pts = clouds.points[f][clouds.mask[f], :3]
        assert np.min(np.linalg.norm(pts - out.tracks[i, f], axis=1)) < 1e-5
    per_frame = out.local.reshape(len(q), -1, 3)
    for p in per_frame:  # without replacement while enough points are visible
        assert len({tuple(x) for x in p.round(7)}) == len(p)


def test_query_frames_jnp_equals_numpy_for_every_length():
    lengths = np.arange(1, 201)
    for nq in (1, 3, 4, 7, 16):
        q, count = jax.jit(jax.vmap(lambda n: tr.query_frames_jnp(n, nq)))(jnp.asarray(lengths))
        q, count = np.asarray(q), np.asarray(count)
        assert q.shape == (len(lengths), nq) and q.dtype == np.int32
        for n, row, c in zip(lengths, q, count):
            want = tr.query_frames(int(n), nq)
            assert c == len(want)
            np.testing.assert_array_equal(row[:c], want)
            assert np.all(row[c:] == 0)
        np.testing.assert_array_equal(np.asarray(tr.query_frames_jnp(7, nq)[0])[: min(nq, 7)],
                                      tr.query_frames(7, nq))  # a static length too


def test_tracks_of_a_traced_length_use_only_its_frames(episode):
    out, args, cam = episode["out"], episode["args"], episode["cam"]
    m = mjx.put_model(episode["m"], impl="jax")
    d0 = mjx.make_data(episode["m"], impl="jax")

    @jax.jit
    def run(key, length):
        gx, gm, xp, xq = args
        clouds = episode_clouds(cam, m, d0, gx, gm, xp, xq, N_POINTS)
        return tr.episode_tracks(key, cam, m, d0, clouds, xp, xq, gx, gm, N_TRACKS,
                                 CFG.n_query_frames, CFG.visibility_tol, n_frames=length)

    for n in (1, 2, 5, T):
        got = jax.tree.map(np.asarray, run(jax.random.key(0), jnp.int32(n)))
        q = tr.query_frames(n, CFG.n_query_frames)
        per = -(-N_TRACKS // len(q))
        np.testing.assert_array_equal(got.query_frame, np.repeat(q, per)[:N_TRACKS])
        assert got.tracks.shape == (N_TRACKS, T, 3) and np.all(got.body >= 0)
        if n == T:  # the whole episode: the static path's tracks
            for x, y in zip(got, out):
                np.testing.assert_array_equal(x, y)
    assert run._cache_size() == 1


def test_sampling_cycles_when_few_points_are_valid():
    mask = np.zeros((2, 10), bool)
    mask[0, [1, 4, 7]] = True
    mask[1, 2] = True
    body = np.arange(20, dtype=np.int32).reshape(2, 10)
    clouds = Cloud(points=jnp.zeros((2, 10, 7)), mask=jnp.asarray(mask), body=jnp.asarray(body),
                   local=jnp.zeros((2, 10, 3)))
    sample = jax.jit(tr.sample_tracks, static_argnums=(2, 3))
    b, _, qf = sample(jax.random.key(1), clouds, 12, 2)
    b, qf = np.asarray(b), np.asarray(qf)
    np.testing.assert_array_equal(qf, [0] * 6 + [1] * 6)
    assert sorted(set(b[:6])) == [1, 4, 7] and np.all(np.bincount(b[:6])[[1, 4, 7]] == 2)
    assert set(b[6:]) == {12}
    b2, _, _ = sample(jax.random.key(1), clouds, 12, 2)
    np.testing.assert_array_equal(b, np.asarray(b2))
    # an episode of 1 frame (the rest padding): every track starts there, its first query frame
    b1, _, qf1 = jax.jit(tr.sample_tracks, static_argnums=(2, 3))(
        jax.random.key(1), clouds, 12, 2, jnp.int32(1))
    np.testing.assert_array_equal(np.asarray(qf1), np.zeros(12))
    assert sorted(set(np.asarray(b1))) == [1, 4, 7]


def test_carry_matches_numpy_rigid_transform(episode):
    out, rec, m = episode["out"], episode["rec"], episode["m"]
    static = m.body_weldid[out.body] == 0
    moving = ~static
    assert static.any() and moving.any()
    # points on static bodies (floor, wall) stay put
    np.testing.assert_allclose(out.tracks[static], np.repeat(
        out.tracks[static, :1], T, axis=1), atol=1e-6)
    # points on the object follow its pose: p_t = R_t R_q^T (p_q - x_q) + x_t
    for i in np.flatnonzero(moving):
        b, f = out.body[i], out.query_frame[i]
        p_q = out.tracks[i, f]
        for t in range(T):
            want = rec["xmat"][t, b] @ rec["xmat"][f, b].T @ (p_q - rec["xpos"][f, b]) + rec["xpos"][t, b]
            np.testing.assert_allclose(out.tracks[i, t], want, atol=2e-5)
    on_obj = out.body == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "obj")
    assert np.linalg.norm(out.tracks[on_obj, -1] - out.tracks[on_obj, 0], axis=-1).min() > 0.05
    np.testing.assert_allclose(tr.carry(jnp.asarray(out.body), jnp.asarray(out.local),
                                        jnp.asarray(rec["xpos"]), jnp.asarray(rec["xmat"])),
                               out.tracks, atol=1e-5)


def visibility_ref(m, datas, cam, body, pts, tol):
    """C mj_ray towards each carried point; in view, same body, depth within tol."""
    rot = np.asarray(cam.extrinsics, np.float64)[:3, :3]
    k = np.asarray(cam.intrinsics, np.float64)
    origin = np.asarray(cam.origin, np.float64)
    group = np.asarray(CFG.geomgroup, np.uint8)
    gid = np.zeros(1, np.int32)
    vis = np.zeros(pts.shape[:2], bool)
    for i in range(pts.shape[0]):
        for t in range(pts.shape[1]):
            pc = rot.T @ (pts[i, t] - origin)
            u, v, _ = k @ (pc / pc[2])
            if not (pc[2] > 0 and -0.5 <= u <= CFG.width - 0.5 and -0.5 <= v <= CFG.height - 0.5):
                continue
            dist = mujoco.mj_ray(m, datas[t], origin, (pts[i, t] - origin) / pc[2], group, 1, -1, gid)
            vis[i, t] = gid[0] >= 0 and m.geom_bodyid[gid[0]] == body[i] and abs(dist - pc[2]) <= tol
    return vis


def test_visibility_matches_c_rays_and_occlusion_flips_it(episode):
    out, m = episode["out"], episode["m"]
    ref = visibility_ref(m, episode["datas"], episode["cam"], out.body, out.tracks.astype(np.float64),
                         CFG.visibility_tol)
    np.testing.assert_array_equal(out.visible, ref)
    # a sampled point is seen at its query frame
    assert out.visible[np.arange(N_TRACKS), out.query_frame].all()
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "obj")
    on_obj = (out.body == obj) & (out.query_frame != OCCLUDED[0])
    assert on_obj.sum() >= 5
    assert not out.visible[on_obj][:, list(OCCLUDED)].any()  # behind the occluder
    seen = out.visible[on_obj]
    assert seen[:, 1].sum() > 0 and seen[:, 4].sum() > 0  # seen before and after
    assert not out.visible.all()  # turning the object hides some of its own points too


def test_batched_episodes_match_single(episode):
    run, args = episode["run"], episode["args"]
    keys = jax.random.split(jax.random.key(5), 2)
    batched = jax.jit(jax.vmap(run, in_axes=(0, None, None, None, None)))(keys, *args)
    for i in range(2):
        single = run(keys[i], *args)
        for x, y in zip(jax.tree.leaves(batched), jax.tree.leaves(single)):
            np.testing.assert_allclose(np.asarray(x)[i], np.asarray(y), atol=1e-6)

