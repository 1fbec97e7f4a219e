"""Generic training machinery (the FCrP policy reuses it): exact resume, NaN guard, checkpoints,
metrics. A small noisy regression stands in for the model so that only the machinery is timed."""
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfcrp_jax.config import OptimConfig, TrainConfig
from sfcrp_jax.data.synthetic_flow import grain_batches
from sfcrp_jax.train.checkpoint import Checkpointer
from sfcrp_jax.train.ema import ema_decay, ema_update
from sfcrp_jax.train.loop import NonFiniteLossError, run_training
from sfcrp_jax.train.metrics import read_metrics
from sfcrp_jax.train.optim import lr_schedule, make_optimizer
from sfcrp_jax.train.sharding import jit_step, make_mesh, replicate, shard_batch
from sfcrp_jax.train.state import create_train_state, make_train_step
from sfcrp_jax.train.stop import deferred_sigint


@pytest.fixture(autouse=True)
def default_sigint():
    """Ctrl-C as an interactive shell delivers it, also where the suite was started with SIGINT
    ignored (a background job of a non-interactive shell, nohup): deferred_sigint leaves an
    ignored SIGINT alone by design."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


TRAIN = TrainConfig(steps=6, log_every=1, ckpt_every=3, eval_every=1000, keep_checkpoints=5,
                    progress=False, ema=True, optim=OptimConfig(lr=1e-2, warmup_steps=2))


def loss_fn(params, batch, key):
    """MLP regression with input noise drawn from the step key (resume must restore the PRNG)."""
    x = batch["x"] + 0.1 * jax.random.normal(key, batch["x"].shape)
    pred = jnp.tanh(x @ params["w1"]) @ params["w2"]
    loss = jnp.mean((pred - batch["y"]) ** 2)
    return loss, {"mae": jnp.mean(jnp.abs(pred - batch["y"]))}


class StopAfter:
    """A data iterator that dies after ``n`` batches, as a preempted job would."""

    def __init__(self, it, n):
        self.it, self.n = it, n

    def __next__(self):
        if self.n == 0:
            raise KeyboardInterrupt("preempted")
        self.n -= 1
        return next(self.it)

    def get_state(self):
        return self.it.get_state()

    def set_state(self, s):
        self.it.set_state(s)


class SignalAt(StopAfter):
    """Sends this process a SIGINT (Ctrl-C) while drawing batch ``n`` (1-based)."""

    def __next__(self):
        self.n -= 1
        if self.n == 0:
            os.kill(os.getpid(), signal.SIGINT)
        return next(self.it)


class PoisonAt(StopAfter):
    """Yields NaN targets in batch number ``n`` (1-based)."""

    def __next__(self):
        self.n -= 1
        b = next(self.it)
        return dict(b, y=np.full_like(b["y"], np.nan)) if self.n == 0 else b


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(0)
    samples = [{"x": rng.normal(size=4).astype(np.float32),
                "y": rng.normal(size=2).astype(np.float32)} for _ in range(20)]
    params = {"w1": jnp.asarray(rng.normal(size=(4, 8)), jnp.float32),
              "w2": jnp.asarray(rng.normal(size=(8, 2)), jnp.float32)}
    tx = make_optimizer(TRAIN.optim, TRAIN.steps)
    state = create_train_state(params, tx, seed=1, use_ema=True)
    mesh = make_mesh()
    step = jit_step(make_train_step(loss_fn, tx, lr_schedule(TRAIN.optim, TRAIN.steps),
                                    ema=TRAIN.optim), mesh)
    return samples, mesh, state, step


def run(setup, workdir, batches, resume=False, cfg=TRAIN):
    _, mesh, state, step = setup
    return run_training(cfg=cfg, workdir=workdir, state=state, step_fn=step, batches=batches,
                        mesh=mesh, resume=resume, config=cfg)


def leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(tree))]


def test_interrupted_and_resumed_run_matches_straight_run(setup, tmp_path):
    samples = setup[0]
    straight = run(setup, tmp_path / "a", grain_batches(samples, 4, seed=3))
    with pytest.raises(KeyboardInterrupt):
        run(setup, tmp_path / "b", StopAfter(grain_batches(samples, 4, seed=3), 4))
    assert Checkpointer(tmp_path / "b" / "checkpoints", 5).latest_step() == 3
    resumed = run(setup, tmp_path / "b", grain_batches(samples, 4, seed=3), resume=True)
    assert int(resumed.step) == int(straight.step) == 6
    for a, b in zip(leaves(straight), leaves(resumed)):  # params, EMA, Adam state, PRNG
        np.testing.assert_array_equal(a, b)
    # the run moved away from its initialisation, so equality is not trivial
    assert not np.array_equal(leaves(setup[2].params)[0], leaves(straight.params)[0])
    assert not np.array_equal(leaves(straight.ema_params)[0], leaves(straight.params)[0])
    recs = read_metrics(tmp_path / "b")
    assert [r["step"] for r in recs if r["split"] == "train"] == [1, 2, 3, 4, 5, 6]
    assert (tmp_path / "b" / "config.yaml").exists()
    assert list((tmp_path / "b" / "tb").iterdir())
    assert all(np.isfinite(r["loss"]) and r["steps_per_s"] > 0 for r in recs)
    with pytest.raises(FileExistsError, match="--resume"):
        run(setup, tmp_path / "b", grain_batches(samples, 4, seed=3))


@pytest.mark.parametrize("where", ["next", "step", "eval"])
def test_ctrl_c_checkpoints_the_step_it_lands_in_and_resumes_exactly(setup, tmp_path, where):
    """A SIGINT while drawing batch 4, inside step 4's jitted call (whose input state is donated,
    so a KeyboardInterrupt there would leave nothing to save) or in step 4's evaluation: the run
    stops after a whole step with its checkpoint (5 for the evaluation: the step after it) and
    the resumed run equals the straight one."""
    samples, mesh, state, step = setup
    cfg = TrainConfig(**{**TRAIN.__dict__, "eval_every": 2})
    straight = run_training(cfg=cfg, workdir=tmp_path / "a", state=state, step_fn=step,
                            batches=grain_batches(samples, 4, seed=3), mesh=mesh,
                            eval_fn=lambda st, s: {"m": float(s)})
    calls = [0]

    def step_fn(st, b):
        calls[0] += 1
        if where == "step" and calls[0] == 4:
            os.kill(os.getpid(), signal.SIGINT)
        return step(st, b)

    def eval_fn(st, s):
        if where == "eval" and s == 4:
            os.kill(os.getpid(), signal.SIGINT)
        return {"m": float(s)}

    batches = grain_batches(samples, 4, seed=3)
    kw = dict(cfg=cfg, workdir=tmp_path / "b", state=state, mesh=mesh, eval_fn=eval_fn)
    with pytest.raises(KeyboardInterrupt):
        run_training(step_fn=step_fn, batches=SignalAt(batches, 4) if where == "next"
                     else batches, **kw)
    stopped = 5 if where == "eval" else 4
    assert Checkpointer(tmp_path / "b" / "checkpoints", 5).all_steps() == [3, stopped]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    resumed = run_training(step_fn=step, batches=grain_batches(samples, 4, seed=3), resume=True,
                           **kw)
    for a, b in zip(leaves(straight), leaves(resumed)):  # params, EMA, Adam state, PRNG
        np.testing.assert_array_equal(a, b)
    recs = read_metrics(tmp_path / "b")
    assert [r["step"] for r in recs if r["split"] == "train"] == [1, 2, 3, 4, 5, 6]
    assert [r["step"] for r in recs if r["split"] == "eval"] == [2, 4, 6]


def test_second_ctrl_c_interrupts_at_once():
    with deferred_sigint() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.requested
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            signal.sigtimedwait([], 0.1)  # a bytecode boundary for the handler to run at
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_nan_loss_stops_and_keeps_last_good_checkpoint(setup, tmp_path):
    samples, mesh, state, _ = setup
    with pytest.raises(NonFiniteLossError, match=r"step 5 .*Last good checkpoint: step 3"):
        run(setup, tmp_path, PoisonAt(grain_batches(samples, 4, seed=0), 5))
    ck = Checkpointer(tmp_path / "checkpoints", 5)
    assert ck.all_steps() == [3]
    restored, data_state = ck.restore(state)
    assert int(restored.step) == 3 and data_state == {"next_index": 3}
    assert all(np.all(np.isfinite(x)) for x in leaves(restored))


def test_keeps_only_last_k_checkpoints(setup, tmp_path):
    cfg = TrainConfig(**{**TRAIN.__dict__, "ckpt_every": 2, "keep_checkpoints": 2})
    run(setup, tmp_path, grain_batches(setup[0], 4, seed=0), cfg=cfg)
    assert Checkpointer(tmp_path / "checkpoints", 2).all_steps() == [4, 6]
    assert not list((tmp_path / "checkpoints").glob("*tmp*"))


def test_train_step_guard_leaves_state_unchanged_on_nan(setup):
    samples, mesh, state, step = setup
    batch = {k: np.stack([s[k] for s in samples[:4]]) for k in samples[0]}
    batch["x"][0, 0] = np.inf
    before = leaves(state)
    new, m = step(replicate(state, mesh), shard_batch(batch, mesh))
    assert not bool(m["finite"])
    for a, b in zip(before, leaves(new)):
        np.testing.assert_array_equal(a, b)


def test_lr_schedule_warmup_then_cosine():
    cfg = OptimConfig(lr=1e-3, warmup_steps=10)
    s = lr_schedule(cfg, 110)
    np.testing.assert_allclose([s(0), s(5), s(10), s(60), s(110)],
                               [0.0, 5e-4, 1e-3, 5e-4, 0.0], atol=1e-9)


def test_ema_decay_and_update_match_reference():
    steps = np.array([0, 1, 10, 10**6])
    ref = np.minimum(1 - (1 + steps.astype(float)) ** -0.75, 0.9999)
    ref[0] = 0.0
    np.testing.assert_allclose(ema_decay(steps, 0.75, 0.9999), ref, rtol=1e-6)
    out = ema_update({"w": np.ones(3)}, {"w": np.zeros(3)}, 0.9)
    np.testing.assert_allclose(out["w"], 0.9)


class EvalInterrupted(Exception):
    pass


def test_torn_metrics_line_and_fresh_rerun_keep_each_step_once(setup, tmp_path):
    samples = setup[0]
    with pytest.raises(KeyboardInterrupt):
        run(setup, tmp_path, StopAfter(grain_batches(samples, 4, seed=3), 4))
    with open(tmp_path / "metrics.jsonl", "a") as fh:
        fh.write('{"step": 4, "split": "tr')  # killed mid-write
    run(setup, tmp_path, grain_batches(samples, 4, seed=3), resume=True)
    assert [r["step"] for r in read_metrics(tmp_path) if r["split"] == "train"] == [1, 2, 3, 4,
                                                                                   5, 6]
    # a fresh run over a directory with metrics but no checkpoints starts the file again
    other = tmp_path / "other"
    with pytest.raises(KeyboardInterrupt):
        run(setup, other, StopAfter(grain_batches(samples, 4, seed=3), 2))
    assert not Checkpointer(other / "checkpoints", 5).all_steps()
    run(setup, other, grain_batches(samples, 4, seed=3))
    assert [r["step"] for r in read_metrics(other) if r["split"] == "train"] == [1, 2, 3, 4, 5,
                                                                                6]


def test_eval_of_a_checkpoint_step_survives_a_kill_after_the_checkpoint(setup, tmp_path):
    _, mesh, state, step = setup
    samples = setup[0]
    cfg = TrainConfig(**{**TRAIN.__dict__, "eval_every": 3})

    def eval_fn(st, s):
        if s == 3 and not (tmp_path / "killed").exists():
            (tmp_path / "killed").touch()
            raise EvalInterrupted  # the process dies around the checkpoint of step 3
        return {"m": float(s)}

    kw = dict(cfg=cfg, workdir=tmp_path, state=state, step_fn=step, mesh=mesh, eval_fn=eval_fn)
    with pytest.raises(EvalInterrupted):
        run_training(batches=grain_batches(samples, 4, seed=3), **kw)
    run_training(batches=grain_batches(samples, 4, seed=3), resume=True, **kw)
    assert [r["step"] for r in read_metrics(tmp_path) if r["split"] == "eval"] == [3, 6]


def _corrupt(step_dir):
    """Overwrite every array data file of an orbax checkpoint with garbage."""
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and "d" in p.parts]
    assert files
    for p in files:
        p.write_bytes(b"\0garbage" * 8)


def test_corrupt_latest_checkpoint_falls_back_to_the_previous_step(setup, tmp_path, capfd):
    samples = setup[0]
    straight = run(setup, tmp_path / "b", grain_batches(samples, 4, seed=3))
    # checkpoints 3 and 6 exist; 6 gets damaged
    _corrupt(tmp_path / "b" / "checkpoints" / "6")
    resumed = run(setup, tmp_path / "b", grain_batches(samples, 4, seed=3), resume=True)
    err = capfd.readouterr().err
    assert "checkpoint of step 6 in" in err and "is unreadable" in err and "moved to" in err
    for a, b in zip(leaves(straight), leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    assert [p.name.split(".")[0] for p in (tmp_path / "b" / "checkpoints.corrupt").iterdir()] \
        == ["6"]
    # every checkpoint damaged: one clear error, no raw tensorstore traceback
    for s in (3, 6):
        _corrupt(tmp_path / "b" / "checkpoints" / str(s))
    from sfcrp_jax.train.checkpoint import CheckpointError
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        run(setup, tmp_path / "b", grain_batches(samples, 4, seed=3), resume=True)


def test_params_only_restore_skips_a_damaged_latest_step(setup, tmp_path, capfd):
    """``restore_params`` (evaluation, the agent, predict-flows): a damaged latest checkpoint
    is skipped for the previous step and left in place; none readable: CheckpointError."""
    import jax

    from sfcrp_jax.train.checkpoint import CheckpointError, restore_params

    samples, _, state, _ = setup
    run(setup, tmp_path, grain_batches(samples, 4, seed=3))  # checkpoints 3 and 6
    shape = jax.eval_shape(lambda: state.params)
    p6, s6 = restore_params(tmp_path / "checkpoints", shape)
    _corrupt(tmp_path / "checkpoints" / "6")
    p3, s3 = restore_params(tmp_path / "checkpoints", shape)
    assert (s6, s3) == (6, 3) and "step 6" in capfd.readouterr().err
    assert (tmp_path / "checkpoints" / "6").exists()  # read-only: nothing moved
    assert any(np.any(np.asarray(a) != np.asarray(b)) for a, b in zip(leaves(p6), leaves(p3)))
    with pytest.raises(CheckpointError, match="step 6 is unreadable"):
        restore_params(tmp_path / "checkpoints", shape, step=6)
    _corrupt(tmp_path / "checkpoints" / "3")
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        restore_params(tmp_path / "checkpoints", shape)
