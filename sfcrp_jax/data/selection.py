"""Which stored episodes train and which are held out, from DataConfig (numpy-free, no jax).

The paper's data settings ("R10+H30", "R1+H9", 4-fold over Pick Bowl #0-3) are DataConfig
values; this module turns them into episode lists. Per task, in store order:

- robot episodes (optionally only of ``robot_settings``): held out are those whose stored
  ``split`` is not "train", plus every robot episode of ``heldout_settings`` when that is set,
  else the last ``heldout_robot_episodes``; the first ``max_robot_episodes`` of the rest train.
- human episodes (optionally only of ``human_settings``) with split "train": the first
  ``max_human_episodes`` train.
- for the tasks in ``setting_tasks`` (Pick Bowl: the paper counts each of its settings as a task,
  "10 robot demonstrations per task") the two ``max_*_episodes`` limits apply per setting; the
  held-out count stays per task name (an evaluation set, not a data setting). Human demos are never held out by setting: covering unseen
  settings with human video is the point of cross-embodiment training.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from sfcrp_jax.config import DataConfig

if TYPE_CHECKING:
    from sfcrp_jax.data.store import DatasetReader, EpisodeInfo


@dataclass(frozen=True)
class EpisodeSplit:
    train: tuple["EpisodeInfo", ...]
    heldout: tuple["EpisodeInfo", ...]


def _limit(items: list, n: int) -> list:
    return items if n < 0 else items[:n]


def _limit_per(items: list, n: int, per_setting: bool) -> list:
    """The first ``n`` of ``items`` (all if n < 0), counted per setting when asked."""
    if not per_setting:
        return _limit(items, n)
    settings = sorted({e.setting for e in items})
    return [e for s in settings for e in _limit([e for e in items if e.setting == s], n)]


def select_episodes(reader: "DatasetReader", cfg: DataConfig) -> EpisodeSplit:
    """Training and held-out robot episodes (and training human episodes) of ``reader``."""
    chosen = reader.select(tasks=cfg.tasks or None, embodiments=cfg.embodiments or None)
    by_task: dict[str, list] = {}
    for e in chosen:
        by_task.setdefault(e.task_name, []).append(e)
    train, heldout = [], []
    for eps in by_task.values():
        robot = [e for e in eps if e.embodiment == "robot"
                 and (not cfg.robot_settings or e.setting in cfg.robot_settings)]
        held = [e for e in robot if e.split != "train"]
        rest = [e for e in robot if e.split == "train"]
        if cfg.heldout_settings:
            held += [e for e in rest if e.setting in cfg.heldout_settings]
            rest = [e for e in rest if e.setting not in cfg.heldout_settings]
        elif cfg.heldout_robot_episodes > 0:
            k = min(cfg.heldout_robot_episodes, len(rest))
            held, rest = held + rest[len(rest) - k:], rest[:len(rest) - k]
        human = [e for e in eps if e.embodiment == "human" and e.split == "train"
                 and (not cfg.human_settings or e.setting in cfg.human_settings)]
        per_setting = eps[0].task_name in cfg.setting_tasks
        train += _limit_per(rest, cfg.max_robot_episodes, per_setting)
        train += _limit_per(human, cfg.max_human_episodes, per_setting)
        heldout += held
    key = lambda e: e.index  # noqa: E731
    return EpisodeSplit(tuple(sorted(train, key=key)), tuple(sorted(heldout, key=key)))
