"""Closed-loop success of a tiny FCrP with ground-truth flow (CPU-sized): does a training or
deployment change help a policy that sees correct flow?

Expert demos of Pick Bowl are rolled out from known reset keys: ``--train`` per setting go to
the training store, ``--eval`` per setting only give their initial states and their flows (the
ground-truth flow at deployment, ``evaluate.demo_flow_policy``). Each variant
``NAME:TRAIN_OVERRIDES:DEPLOY_OVERRIDES`` (overrides comma-separated) trains a policy with
``sfcrp train-policy`` and runs it closed loop on the training demos' and the held-out demos'
initial states for the task's whole episode (``sim.tasks.episode_steps``); deploy overrides
may break the config invariants on purpose (they are measured, not refused). Prints one JSON row per variant: successes (in all and per setting) and furthest phases.

    python benchmarks/gt_flow_policy.py --settings 0,1 --train 2 --eval 3 --steps 1500 \\
        pad:: mask:fcrp.mask_past_end=true: cad16::fcrp.flow_every=16

``--policy-run RUN`` evaluates an already trained policy (e.g. ``RUN_DIR/policy`` of a main job)
instead: no training demos, the demos and the closed loop use that run's config, and each
variant's TRAIN_OVERRIDES must be empty (``base::`` or ``cad16::fcrp.flow_every=16``).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sfcrp_jax import evaluate as ev
from sfcrp_jax import run_checks
from sfcrp_jax.cli import main as cli_main
from sfcrp_jax.config import load_config
from sfcrp_jax.data.store import DatasetReader, DatasetWriter
from sfcrp_jax.policy_train import load_policy
from sfcrp_jax.sim.demos import DemoGenerator

SMALL = ["sim.camera.width=20", "sim.camera.height=15", "data.n_points=320"]


def demos(gen, keys, settings, store):
    """Expert demos from the closed loop's reset keys (split(key, 3)[0]) into ``store``."""
    env = gen.env
    k = jax.vmap(lambda key: jax.random.split(key, 3))(keys)
    states = jax.vmap(env.reset)(k[:, 0], settings)
    plans = jax.vmap(env.expert_plan)(k[:, 1], states)
    _, frames = env.batched_plan_rollout(gen.episode_steps)(states, plans)
    n = int(gen.demo_length(np.asarray(plans.duration)).max())
    ok = np.asarray(frames.success)[:, n - 1]
    with DatasetWriter(store) as w:
        for i in range(len(settings)):
            w.append(gen.episode(jax.random.fold_in(keys[i], 1),
                                 jax.tree.map(lambda x: x[i, :n], frames), int(settings[i])))
    return n, ok


def parse_variant(text):
    name, train, deploy = (text.split(":") + ["", ""])[:3]
    split = lambda s: [x for x in s.split(",") if x]  # noqa: E731
    return name, split(train), split(deploy)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("variants", nargs="+", help="NAME:TRAIN_OVERRIDES:DEPLOY_OVERRIDES")
    p.add_argument("--preset", default="policy_tiny")
    p.add_argument("--settings", default="0,1")
    p.add_argument("--train", type=int, default=2, help="training demos per setting")
    p.add_argument("--eval", type=int, default=3, help="held-out initial states per setting")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--workdir", default=None)
    p.add_argument("--policy-run", default=None, help="evaluate this trained policy run")
    a = p.parse_args(argv)
    if a.policy_run:
        a.train = 0
    root = Path(a.workdir or tempfile.mkdtemp(prefix="gt_flow_policy_"))
    settings = [int(s) for s in a.settings.split(",")]
    base = SMALL + ["data.heldout_robot_episodes=0", "data.batch_size=32",
                    f"policy_train.steps={a.steps}", f"policy_train.eval_every={a.steps}",
                    f"policy_train.ckpt_every={a.steps}", "policy_train.log_every=500",
                    "policy_train.eval_samples=0", "diffusion.num_inference_steps=4"]
    cfg0 = (load_config(str(Path(a.policy_run) / "config.yaml")) if a.policy_run
            else load_config(a.preset, base))
    gen = DemoGenerator(cfg0, "pick_bowl", "robot")
    per = a.train + a.eval
    s = np.repeat(np.asarray(settings, np.int32), per)
    keys = jax.random.split(jax.random.PRNGKey(a.seed), len(s))
    train = np.tile(np.arange(per) < a.train, len(settings))
    t0 = time.time()
    stores = {}
    parts = [(p, m) for p, m in (("train", train), ("eval", ~train)) if m.any()]
    for part, m in parts:
        stores[part] = root / f"store_{part}"
        if not stores[part].exists():
            n, ok = demos(gen, keys[m], jnp.asarray(s[m]), stores[part])
            assert ok.all(), f"an expert demo of the {part} set failed"
    print(f"demos: {time.time() - t0:.0f} s", file=sys.stderr)
    readers = {k: DatasetReader(v) for k, v in stores.items()}
    order = np.concatenate([np.flatnonzero(train), np.flatnonzero(~train)])
    trial_settings = s[order]  # the closed loop's environments' settings, in its order
    seen = np.concatenate([np.ones(train.sum(), bool), np.zeros((~train).sum(), bool)])
    loops = {}
    for name, train_ov, deploy_ov in map(parse_variant, a.variants):
        t0 = time.time()
        runs = sorted(root.glob("run_*"))  # variants with the same training share its run
        same = [r for r in runs if (r / "train.json").exists()
                and json.loads((r / "train.json").read_text()) == train_ov]
        run = same[0] if same else root / f"run_{name}"
        if a.policy_run:
            if train_ov:
                raise SystemExit(f"variant {name}: --policy-run takes no training overrides")
            run = Path(a.policy_run)
        elif not (run / "checkpoints").exists():
            assert cli_main(["train-policy", a.preset, *base, *train_ov,
                             f"data.path={stores['train']}",
                             f"policy_train.workdir={run}"]) == 0
            (run / "train.json").write_text(json.dumps(train_ov))
        t_train = time.time() - t0
        cfg, policy, norm = load_policy(run)
        if deploy_ov:
            cfg = load_config(str(run / "config.yaml"), deploy_ov)
        tabs = [ev.demo_tables(readers[k], cfg) for k, _ in parts]
        n = max(max(t["actions"].shape[1] for t in tabs), gen.episode_steps)  # the task's length
        pad = lambda x: np.concatenate([x, np.repeat(x[:, -1:], n - x.shape[1], 1)], 1)  # noqa
        tab = jax.tree.map(lambda *x: np.concatenate([pad(y) for y in x]), *tabs)
        params = {"policy": ev.agent_params(None, policy, norm, cfg.fcrp)["policy"], "norm": norm,
                  "demo": jnp.arange(len(order)), "mode": jnp.zeros(len(order), jnp.int32),
                  **jax.tree.map(jnp.asarray, tab)}
        check = run_checks.check_cadence
        run_checks.check_cadence = lambda f: None  # measure configs the checks refuse
        import sfcrp_jax.agent as agent_mod
        agent_mod.check_cadence = run_checks.check_cadence
        try:
            key = (cfg.fcrp, cfg.diffusion, n)
            if key not in loops:
                loops[key] = ev.ClosedLoop(DemoGenerator(cfg, "pick_bowl", "robot", env=gen.env),
                                           ev.demo_flow_policy(cfg))
            out = loops[key].compiled(n)(params, keys[order], jnp.asarray(trial_settings))
            out = jax.tree.map(np.asarray, out._asdict())
        finally:
            run_checks.check_cadence = agent_mod.check_cadence = check
        far = ev.furthest_phase(out["phases"])
        names = ["none"] + list(ev.get_task("pick_bowl").phase_names)
        row = {"variant": name, "train": train_ov, "deploy": deploy_ov,
               "train_s": round(t_train), "total_s": round(time.time() - t0)}
        for part, m in (("seen", seen), ("held_out", ~seen)):
            if not m.any():
                continue
            row[part] = {"successes": int(out["success"][m].sum()), "trials": int(m.sum()),
                         "final_successes": int(out["final_success"][m].sum()),
                         "furthest": {nm: int((far[m] == i).sum()) for i, nm in enumerate(names)},
                         "by_setting": {int(k): int(out["success"][m & (trial_settings == k)].sum())
                                        for k in np.unique(trial_settings[m])}}
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
