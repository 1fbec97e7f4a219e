"""Checks of a training run directory made before anything is written to it (no jax import).

``check_run_dir`` refuses a fresh run over existing checkpoints and, on ``--resume``, compares
the run's ``config.yaml`` with the config it is resumed with: every changed key is reported,
and a change that breaks exact resume (anything the trained state, the data order or the
learning-rate schedule depends on) is refused unless ``allow_changes``.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Optional

import yaml

from sfcrp_jax.config import ConfigError, to_dict

# the config sections each training command depends on; changes elsewhere cannot break it
SECTIONS = {"flow_train": ("data", "sfcr", "flow_train"),
            "policy_train": ("data", "fcrp", "diffusion", "query", "policy_train")}
# keys (within the sections above) that change only logging, evaluation or I/O
SAFE = {"progress", "log_every", "eval_every", "ckpt_every", "keep_checkpoints",
        "async_checkpoint", "workdir", "eval_samples", "eval_tracks", "plot_samples",
        "read_threads", "cache_mib", "prefetch_batches"}


def checkpoint_steps(workdir: str | Path) -> list[int]:
    """Steps of the finished checkpoints in ``workdir/checkpoints`` (orbax names each finished
    step's directory by its number; unfinished saves carry a suffix)."""
    d = Path(workdir) / "checkpoints"
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix[:-1]: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}{k}."))
    return out


def config_changes(saved: dict, cfg: Any) -> list[tuple[str, Any, Any]]:
    """(key, saved value, new value) of every key present in both ``saved`` (a loaded
    config.yaml) and ``cfg`` whose value differs."""
    old, new = _flatten(saved), _flatten(to_dict(cfg))
    return [(k, old[k], new[k]) for k in new if k in old and old[k] != new[k]]


def breaks_resume(key: str, section: str) -> bool:
    head, _, rest = key.partition(".")
    return head in SECTIONS[section] and not (head == section and rest in SAFE)


def check_run_dir(workdir: str | Path, cfg: Any, section: Optional[str], resume: bool,
                  allow_changes: bool = False, command: str = "sfcrp") -> None:
    """Raise before anything is written when ``workdir`` cannot take this run.

    FileExistsError: checkpoints exist and ``resume`` is off. ConfigError: resuming with
    changed keys that break exact resume (``section``: ``flow_train`` or ``policy_train``;
    None compares nothing) unless ``allow_changes``. Other changes are reported on stderr.
    """
    workdir = Path(workdir)
    steps = checkpoint_steps(workdir)
    if not resume:
        if steps:
            raise FileExistsError(
                f"{workdir / 'checkpoints'} already holds checkpoints (latest step {steps[-1]});"
                " resume it (--resume) or choose another run directory")
        return
    saved_path = workdir / "config.yaml"
    if section is None or not steps or not saved_path.exists():
        return
    try:
        saved = yaml.safe_load(saved_path.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"{saved_path}: unreadable, cannot compare the config to resume with "
                          f"({str(e).splitlines()[0]})") from None
    changes = config_changes(saved, cfg)
    if not changes:
        return
    shown = "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in changes)
    bad = [k for k, _, _ in changes if breaks_resume(k, section)]
    if bad and not allow_changes:
        raise ConfigError(
            f"--resume of {workdir} with changed config ({shown}): {', '.join(bad)} "
            "break exact resume; pass --allow-config-change to resume with them anyway, or "
            "train into a new run directory")
    print(f"{command}: resuming {workdir} with changed config: {shown}", file=sys.stderr,
          flush=True)
