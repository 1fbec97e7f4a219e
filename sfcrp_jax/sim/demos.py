"""Scripted demonstrations -> dataset store (``sfcrp gen-demos``).

For one job (task, embodiment, settings, episodes per setting): batched expert rollouts in one
jitted vmap (``Env.expert_episode``), kept only where the demo's last frame shows success; each
kept episode is cut where its expert ends (+ ``end_margin``, rounded up to ``length_bucket``;
at most the task's ``tasks.episode_steps``, the length every rollout of the task runs) and
appended to the store. A batch with kept episodes is observed in one call of a function
compiled once (``DemoGenerator.observe_batch``): the ray camera renders every frame of the whole
rollout, the frames become fixed-size clouds, and ground-truth tracks start at query frames
within each episode's own length; the host then cuts each episode to its length. Failed
rollouts are retried with new keys, at most ``episodes * max_attempts`` rollouts per setting.
The jobs of one ``generate`` call share one ``DemoGenerator`` per (task, embodiment) and one
rollout batch size (``sim.batch_size``, or the largest of those jobs when smaller), so a task's
held-out job reuses the compiled rollouts and observation of its training job.

A job is deterministic (its keys derive from ``sim.seed``), and every episode it writes carries
``extras["demo_job"]``, the job's fingerprint (``job_fingerprint``). Run again over the same
store, as after an interruption, a job counts the episodes it already wrote and writes only the
missing ones: it replays its rollouts (no rendering) and skips the successes already stored, so
the store ends as an uninterrupted run would have left it, with no duplicates; a finished job
does nothing.

    sfcrp gen-demos OUT --task pick_bowl --settings 0-3 --embodiment robot --episodes 10
    sfcrp gen-demos OUT --preset gen_r10h30          # the paper's R10+H30 set, every task
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from typing import Dict, List, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from sfcrp_jax.config import Config, ConfigError, to_dict
from sfcrp_jax.sim import camera, cloud, tracks
from sfcrp_jax.sim.embodiments import EMBODIMENTS
from sfcrp_jax.sim.env import Env, Frame
from sfcrp_jax.sim.tasks import episode_steps, get_task


SPLITS = ("train", "test")


@dataclasses.dataclass(frozen=True)
class DemoJob:
    task: str
    embodiment: str
    settings: Tuple[int, ...]
    counts: Tuple[int, ...]  # kept episodes of each setting
    split: str = "train"  # the stored episodes' split: "test" ones never train (held out)

    @property
    def episodes(self) -> int:
        return sum(self.counts)


def parse_settings(text: str, task: str) -> Tuple[int, ...]:
    """"0-3" | "0,2,5" | "all" | "robot" (the task's robot-demo settings) -> setting indices."""
    t = get_task(task)
    text = text.strip()
    if text == "all":
        out = tuple(range(t.n_settings))
    elif text == "robot":
        out = tuple(t.robot_settings)
    else:
        out = []
        for part in text.split(","):
            lo, sep, hi = part.partition("-")
            try:
                out += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
            except ValueError:
                raise ConfigError(f"settings {text!r}: expected e.g. '0-3', '0,2', 'all' or 'robot'") from None
        out = tuple(out)
    bad = [s for s in out if not 0 <= s < t.n_settings]
    if not out or bad:
        raise ConfigError(f"settings {text!r}: task {task!r} has settings 0-{t.n_settings - 1}")
    return out


def parse_job(text: str) -> DemoJob:
    """"TASK:EMBODIMENT:SETTINGS:EPISODES[:SPLIT]" (a ``sim.demo_jobs`` entry) -> DemoJob.

    EPISODES: "N" per setting, or "Nt" N in total spread evenly over the settings. SPLIT:
    "train" (default) or "test": held-out episodes (evaluation only, e.g. robot demos of the
    settings only human videos cover), drawn from their own keys."""
    parts = text.split(":")
    if len(parts) not in (4, 5):
        raise ConfigError(f"sim.demo_jobs entry {text!r}: expected "
                          "TASK:EMBODIMENT:SETTINGS:EPISODES[:SPLIT]")
    task, emb, settings, episodes = parts[:4]
    return make_job(task, emb, settings, episodes, where=f"sim.demo_jobs entry {text!r}",
                    split=parts[4] if len(parts) == 5 else "train")


def make_job(task: str, embodiment: str, settings, episodes, where: str = "gen-demos",
             split: str = "train") -> DemoJob:
    """settings: a ``parse_settings`` string or indices; episodes: int or str, per setting
    ("10") or in total ("10t"); split: "train" | "test"."""
    if split not in SPLITS:
        raise ConfigError(f"{where}: split {split!r}, expected one of {SPLITS}")
    if embodiment not in EMBODIMENTS:
        raise ConfigError(f"{where}: embodiment {embodiment!r}, expected one of {EMBODIMENTS}")
    text = str(episodes).strip()
    total = text.endswith("t")
    try:
        get_task(task)
        n = int(text[:-1] if total else text)
    except ValueError as e:
        raise ConfigError(f"{where}: episodes {episodes!r} / task {task!r}: {e}") from None
    if n <= 0:
        raise ConfigError(f"{where}: episodes must be > 0, got {episodes!r}")
    if not isinstance(settings, str):
        settings = ",".join(str(int(s)) for s in settings)
    chosen = parse_settings(settings, task)
    k = len(chosen)
    counts = [n // k + (i < n % k) for i in range(k)] if total else [n] * k
    keep = [(s, c) for s, c in zip(chosen, counts) if c > 0]
    return DemoJob(task, embodiment, tuple(s for s, _ in keep), tuple(c for _, c in keep), split)


def jobs_from_config(cfg: Config) -> List[DemoJob]:
    sim = cfg.sim
    if sim.demo_jobs:
        return [parse_job(j) for j in sim.demo_jobs]
    return [make_job(sim.task, sim.embodiment, sim.settings, sim.episodes)]


class DemoGenerator:
    """Expert rollouts and their observations for one (task, embodiment); compiled once."""

    def __init__(self, cfg: Config, task: str, embodiment: str, env: Env | None = None):
        """``env``: an existing Env of (task, embodiment) built from ``cfg.sim`` (its compiled
        rollouts are reused); by default a new one."""
        self.cfg = cfg
        self.env = env or Env(cfg.sim, task=task, embodiment=embodiment)
        if (self.env.task.name, self.env.embodiment.name) != (task, embodiment):
            raise ValueError(f"env is {self.env.task.name}/{self.env.embodiment.name}, "
                             f"expected {task}/{embodiment}")
        self.cam = camera.make_camera(cfg.sim.camera, self.env.mj_model, self.env.seg)
        self.episode_steps = episode_steps(cfg.sim, self.env.task)  # control steps per rollout
        # one compile per batch size: every episode is observed on the whole rollout length
        self.observe_batch = jax.jit(self._observe_batch)

    def rollouts(self, keys: jax.Array, settings: jax.Array):
        """Expert episodes of a batch: (final States, Frames (B, episode_steps), Plans)."""
        states, plans = self.env.batched_expert_start()(keys, settings)
        final, frames = self.env.batched_plan_rollout(self.episode_steps)(states, plans)
        return final, frames, plans

    def clouds(self, key: jax.Array, frames: Frame, d0) -> cloud.Cloud:
        """Stored clouds (T, N, ...) of one episode's frames (leading axis T): the one place that
        turns simulator poses into what a policy observes (the closed-loop evaluation observes
        through it too). d0: any ``mjx.Data`` of the model (its poses are replaced)."""
        return cloud.episode_clouds(self.cam, self.env.model, d0, frames.geom_xpos,
                                    frames.geom_xmat, frames.xpos, frames.xquat,
                                    self.cfg.data.n_points, key)

    def _observe(self, key: jax.Array, frames: Frame, length: jax.Array):
        """Clouds (T, N, ...) and Tracks (M, T, ...) of one episode whose first ``length``
        (() int, traced, in [1, T]) of the T frames (leading axis) are its own: the tracks'
        query frames lie in [0, length); everything past it is padding for the caller to cut."""
        cam, m, ccfg = self.cam, self.env.model, self.cfg.sim.camera
        d0 = self.env.reset(key, 0).data  # any data of the model: the poses are replaced
        k_cloud, k_tracks = jax.random.split(key)
        clouds = self.clouds(k_cloud, frames, d0)
        tr = tracks.episode_tracks(k_tracks, cam, m, d0, clouds, frames.xpos, frames.xquat,
                                   frames.geom_xpos, frames.geom_xmat, self.cfg.sim.n_tracks,
                                   ccfg.n_query_frames, ccfg.visibility_tol, n_frames=length)
        return clouds, tr

    def _observe_batch(self, keys: jax.Array, frames: Frame, lengths: jax.Array):
        """Observations of a rollout batch (``observe_batch``, jitted once per batch size B).

        keys (B,) the episodes' keys (``fold_in(rollout key, 1)``); frames: Frames
        (B, episode_steps, ...) as ``rollouts`` records them; lengths (B,) int, each episode's
        demo length L in [1, episode_steps] (``demo_length``). Returns Clouds
        (B, episode_steps, N, ...) and Tracks (tracks (B, M, episode_steps, 3), visible
        (B, M, episode_steps), query_frame (B, M) < L, body (B, M), local (B, M, 3)); frames
        past an episode's L are padding (the tracks never start there), cut on the host."""
        t = frames.xpos.shape[1]
        if t != self.episode_steps:
            raise ValueError(f"observe_batch: frames of {t} steps, expected the rollout length "
                             f"{self.episode_steps} (pad shorter episodes; see ``episode``)")
        lengths = jnp.clip(jnp.asarray(lengths, jnp.int32), 1, t)  # ``episodes`` checks them
        return jax.vmap(self._observe)(keys, frames, lengths)

    def demo_length(self, duration: np.ndarray) -> np.ndarray:
        """Frames kept per episode: expert duration + margin, bucketed, at most the rollout
        length ``self.episode_steps``."""
        sim = self.cfg.sim
        n = np.ceil(np.asarray(duration) / self.env.dt).astype(int) + sim.end_margin
        n = -(-n // sim.length_bucket) * sim.length_bucket
        return np.minimum(n, self.episode_steps)

    def episodes(self, keys: jax.Array, frames: Frame, lengths: Sequence[int],
                 settings: Sequence[int], rows: Sequence[int] | None = None) -> list:
        """Store ``Episode``s of a rollout batch, observed in one ``observe_batch`` call.

        keys (B,): each episode's key (``fold_in(rollout key, 1)``); frames: Frames
        (B, episode_steps, ...); lengths (B,) int demo lengths L; settings (B,) int; rows: the
        batch rows to return episodes of (default all), in that order. Episode i holds the
        first L_i frames: points (L, N, 7), points_mask (L, N), tracks (M, L, 3), track_visible
        (M, L), track_query_frame (M,), proprio (L, 3, 3), action (L, 4) (robot only),
        extras["first_stage"] (L,)."""
        from sfcrp_jax.data.store import Episode

        lengths = np.asarray(lengths, np.int64)
        rows = range(len(lengths)) if rows is None else rows
        if not len(rows):
            return []
        if np.any(lengths < 1) or np.any(lengths > self.episode_steps):
            raise ValueError(f"demo lengths {lengths.tolist()}: expected 1..{self.episode_steps}")
        clouds, tr = self.observe_batch(keys, frames, jnp.asarray(lengths, jnp.int32))
        robot = self.env.embodiment.name == "robot"
        got = jax.device_get({
            "points": clouds.points, "mask": clouds.mask, "tracks": tr.tracks,
            "visible": tr.visible, "query_frame": tr.query_frame, "proprio": frames.proprio,
            "lifted": frames.lifted, **({"action": frames.action} if robot else {})})
        out = []
        for i in rows:
            n = int(lengths[i])
            out.append(Episode(
                points=np.asarray(got["points"][i, :n], np.float32),
                points_mask=np.asarray(got["mask"][i, :n], bool),
                tracks=np.asarray(got["tracks"][i, :, :n], np.float32),
                track_visible=np.asarray(got["visible"][i, :, :n], bool),
                track_query_frame=np.asarray(got["query_frame"][i], np.int32),
                embodiment=self.env.embodiment.name,
                task_id=self.env.task.task_id,
                task_name=self.env.task.name,
                setting=int(settings[i]),
                intrinsics=np.asarray(self.cam.intrinsics, np.float64),
                extrinsics=np.asarray(self.cam.extrinsics, np.float64),
                fps=float(self.env.fps),
                proprio=np.asarray(got["proprio"][i, :n], np.float32),
                action=np.asarray(got["action"][i, :n], np.float32) if robot else None,
                success=True,
                extras={"first_stage": np.asarray(got["lifted"][i, :n], bool)},
            ))
        return out

    def episode(self, key: jax.Array, frames: Frame, setting: int):
        """A store ``Episode`` from one episode's frames (leading axis T <= episode_steps,
        already cut to its length): ``episodes`` of a batch of 1, the frames padded to the
        rollout length by repeating the last one."""
        n = int(frames.xpos.shape[0])
        if not 1 <= n <= self.episode_steps:
            raise ValueError(f"episode of {n} frames; expected 1..{self.episode_steps}")
        pad = self.episode_steps - n
        # on the host: no device op (and compile) per distinct length
        batch = jax.tree.map(
            lambda x: np.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1), mode="edge")[None],
            jax.device_get(frames))
        return self.episodes(jnp.asarray(key)[None], batch, [n], [setting])[0]


def _job_key(cfg: Config, job: DemoJob) -> jax.Array:
    key = jax.random.PRNGKey(cfg.sim.seed)
    key = jax.random.fold_in(key, get_task(job.task).task_id)
    key = jax.random.fold_in(key, EMBODIMENTS.index(job.embodiment))
    # held-out jobs draw other initial states than the training job of the same task
    return key if job.split == "train" else jax.random.fold_in(key, 1 + SPLITS.index(job.split))


@dataclasses.dataclass
class JobProgress:
    """Per-setting bookkeeping of a job: episodes still needed, rollouts run, rollouts won."""

    need: Dict[int, int]
    budget: Dict[int, int]  # most rollouts a setting may use
    tries: Dict[int, int] = dataclasses.field(default_factory=dict)
    wins: Dict[int, int] = dataclasses.field(default_factory=dict)

    @classmethod
    def start(cls, job: DemoJob, max_attempts: int) -> "JobProgress":
        need = dict(zip(job.settings, job.counts))
        return cls(need=need, budget={s: c * max_attempts for s, c in need.items()},
                   tries={s: 0 for s in need}, wins={s: 0 for s in need})

    def next_round(self, batch: int) -> List[List[int]]:
        """Batches (each exactly ``batch`` settings) of the next round of rollouts: every
        setting still short gets as many rollouts as it needs (within its budget); the last
        batch is padded by repeating the round, which gives those settings spare tries."""
        queue = [s for s, n in self.need.items() if n > 0 and self.tries[s] < self.budget[s]
                 for _ in range(min(n, self.budget[s] - self.tries[s]))]
        if not queue:
            return []
        queue = queue * math.ceil(batch / len(queue))
        out = [queue[i:i + batch] for i in range(0, len(queue), batch)]
        out[-1] += queue[: batch - len(out[-1])]
        return out

    def summary(self, job: DemoJob) -> Dict:
        return {
            "task": job.task, "embodiment": job.embodiment, "split": job.split,
            "settings": {str(s): {"kept": c - self.need[s], "rollouts": self.tries[s],
                                  "success_rate": self.wins[s] / max(self.tries[s], 1)}
                         for s, c in zip(job.settings, job.counts)},
            "complete": all(v == 0 for v in self.need.values()),
        }


_JOB_FIELDS = ("task", "settings", "embodiment", "episodes", "demo_jobs")


def job_fingerprint(cfg: Config, job: DemoJob) -> np.ndarray:
    """(1,) int64 id of what ``job`` writes under ``cfg``: the job, the simulation section (but
    the fields that only choose jobs) and the cloud size, everything its episodes depend on;
    stored as ``extras["demo_job"]``."""
    sim = {k: v for k, v in to_dict(cfg.sim).items() if k not in _JOB_FIELDS}
    text = json.dumps({"job": dataclasses.asdict(job), "sim": sim,
                       "n_points": cfg.data.n_points}, sort_keys=True)
    digest = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return np.frombuffer(digest, np.int64).copy()


def stored_counts(path, job: DemoJob, tag: np.ndarray) -> Dict[int, int]:
    """Episodes per setting that earlier runs of the job ``tag`` identifies wrote to the store
    at ``path``."""
    from sfcrp_jax.data.store import DatasetReader

    reader = DatasetReader(path)
    counts: Dict[int, int] = {}
    for e in reader.episodes:
        if (e.task_name, e.embodiment) != (job.task, job.embodiment) or \
                "demo_job" not in e.extras or e.setting not in job.settings:
            continue
        if np.array_equal(reader.read(e, "extras/demo_job"), tag):
            counts[e.setting] = counts.get(e.setting, 0) + 1
    return counts


def keep_successes(gen: DemoGenerator, writer, progress: JobProgress, keys: jax.Array,
                   settings: Sequence[int], frames: Frame, plans, bar=None,
                   skip: Dict[int, int] | None = None, tag: np.ndarray | None = None,
                   split: str = "train") -> int:
    """Count a batch of rollouts into ``progress`` and append the successful episodes a setting
    still needs to ``writer`` (cut to their demo length). ``skip``: per setting, successes
    already stored by an earlier run of the job (counted, not written; decremented); ``tag``:
    the job's ``extras["demo_job"]``; ``split``: the episodes' stored split. The whole batch is
    observed in one ``DemoGenerator.episodes`` call (none when nothing is written), episode i
    from the key ``fold_in(keys[i], 1)``. Returns the number written."""
    lengths = gen.demo_length(jax.device_get(plans.duration))
    ok = np.asarray(frames.success)[np.arange(len(settings)), lengths - 1]
    rows = []  # batch rows to write, in order
    for i, s in enumerate(settings):
        progress.tries[s] += 1
        progress.wins[s] += int(ok[i])
        if ok[i] and progress.need[s] > 0:
            progress.need[s] -= 1
            if bar is not None:
                bar.update(1)
            if skip and skip.get(s, 0) > 0:
                skip[s] -= 1
                continue
            rows.append(i)
    if not rows:
        return 0
    # the whole batch in one call (one compile whatever the lengths); episode i: fold_in(key, 1)
    ep_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    for ep in gen.episodes(ep_keys, frames, lengths, settings, rows):
        if tag is not None:
            ep.extras = {**ep.extras, "demo_job": tag}
        ep.split = split
        writer.append(ep)
    return len(rows)


def run_job(cfg: Config, job: DemoJob, writer, progress: bool = True,
            generators: Dict[Tuple[str, str], "DemoGenerator"] | None = None,
            batch: int | None = None) -> Dict:
    """Generate ``job`` into ``writer`` (a ``DatasetWriter``); returns per-setting statistics.

    Episodes an earlier run of the same job wrote to the store are not written again (module
    doc). ``generators``: (task, embodiment) -> DemoGenerator, shared by the jobs of one
    ``generate`` call (filled here), so a held-out job reuses the compiled rollouts and
    observation of the training job of its task and embodiment. ``batch``: environments per
    rollout call (default ``min(sim.batch_size, job.episodes)``); ``generate`` gives every job
    of a generator the same one (a job needing fewer gets spare tries): one compiled shape.
    """
    tag = job_fingerprint(cfg, job)
    stored = stored_counts(writer.root, job, tag)
    state = JobProgress.start(job, cfg.sim.max_attempts)
    name = f"gen-demos {job.task}/{job.embodiment}"
    if stored:
        n = sum(stored.values())
        print(f"{name}: {n} of {job.episodes} episodes already in {writer.root} (an earlier "
              f"run of this job); {'nothing to do' if n >= job.episodes else 'continuing'}",
              file=sys.stderr, flush=True)
    if all(stored.get(s, 0) >= c for s, c in zip(job.settings, job.counts)):
        state.need = {s: 0 for s in state.need}
        return dict(state.summary(job), already_stored=True)
    t_start = time.perf_counter()
    generators = {} if generators is None else generators
    gen = generators.get((job.task, job.embodiment))
    if gen is None:
        gen = generators[(job.task, job.embodiment)] = DemoGenerator(cfg, job.task, job.embodiment)
    batch = batch or max(1, min(cfg.sim.batch_size, job.episodes))
    base, counter = _job_key(cfg, job), 0
    bar = tqdm(total=job.episodes, desc=name, disable=not progress, file=sys.stderr)
    t_roll, calls = 0.0, 0
    while rounds := state.next_round(batch):
        for chunk in rounds:
            keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(counter, counter + batch))
            counter += batch
            t0 = time.perf_counter()
            _, frames, plans = jax.block_until_ready(
                gen.rollouts(keys, jnp.asarray(chunk, jnp.int32)))
            t_roll += time.perf_counter() - t0
            calls += 1
            keep_successes(gen, writer, state, keys, chunk, frames, plans, bar, stored, tag,
                           job.split)
    bar.close()
    total = time.perf_counter() - t_start
    # where a job's time goes (compiles included): the expert rollouts vs observing + writing
    seconds = {"total": round(total, 1), "rollouts": round(t_roll, 1),
               "observe_write": round(total - t_roll, 1), "rollout_calls": calls}
    print(f"{name}: {job.episodes} episodes in {total:.1f} s ({calls} rollout calls of {batch}: "
          f"{t_roll:.1f} s; observe + write {total - t_roll:.1f} s)", file=sys.stderr, flush=True)
    return dict(state.summary(job), seconds=seconds)


def generate(cfg: Config, jobs: Sequence[DemoJob], out: str, progress: bool = True) -> List[Dict]:
    from sfcrp_jax.data.store import DatasetWriter

    with DatasetWriter(out) as writer:
        generators: Dict[Tuple[str, str], DemoGenerator] = {}
        largest: Dict[Tuple[str, str], int] = {}
        for job in jobs:
            k = (job.task, job.embodiment)
            largest[k] = max(largest.get(k, 0), job.episodes)
        return [run_job(cfg, job, writer, progress, generators,
                        max(1, min(cfg.sim.batch_size, largest[(job.task, job.embodiment)])))
                for job in jobs]
