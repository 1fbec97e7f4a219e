"""Orbax checkpoints of the train state plus the data-iterator state (JSON); params-only
restores for evaluation and deployment (``restore_params``).

Saves are asynchronous and atomic (orbax writes a temporary directory and renames it when
complete), the last ``keep`` are kept. The data-iterator state (grain's ``get_state()``) is
stored next to the arrays with ``JsonSave`` so ``--resume`` continues the exact data order.

A latest checkpoint that cannot be read back (damaged files) is skipped for the previous step,
with a one-line notice on stderr (a resumed training run also moves it aside, to
``checkpoints.corrupt/``, so the step can be saved again); ``CheckpointError`` when no step can
be read.
"""
from __future__ import annotations

import json
import shutil
import sys
import uuid
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import jax
import orbax.checkpoint as ocp


def _abstract(tree):
    """ShapeDtypeStructs (with shardings) that tell orbax how to restore ``tree``."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def _encode_data_state(state: Any) -> dict:
    if isinstance(state, (bytes, bytearray)):  # grain.DataLoader iterators give JSON bytes
        return {"json_bytes": bytes(state).decode("utf-8")}
    return {"state": state}


def _decode_data_state(blob: dict) -> Any:
    if "json_bytes" in blob:
        return blob["json_bytes"].encode("utf-8")
    return blob["state"]


class CheckpointError(RuntimeError):
    """No readable checkpoint (all damaged), or a requested step that cannot be read."""


def _reason(e: BaseException) -> str:
    line = (str(e).strip().splitlines() or [""])[0]
    return f"{type(e).__name__}: {line[:300]}"


def _restore_readable(directory: Path, steps: Sequence[int], step: Optional[int],
                     read: Callable[[int], Any],
                     move_aside: Optional[Callable[[int], Path]] = None):
    """``read(step)``; without ``step``, ``read`` of the newest of ``steps`` that can be read,
    a damaged one skipped with a line on stderr (and moved by ``move_aside(step)`` -> its new
    path, when given). FileNotFoundError without checkpoints; CheckpointError when ``step`` is
    missing or damaged, or no step is readable."""
    listed = ", ".join(map(str, sorted(steps)))
    if step is not None:
        if step not in steps:
            raise CheckpointError(f"{directory}: no checkpoint of step {step} (steps: "
                                  f"{listed or 'none'})")
        try:
            return read(step)
        except Exception as e:  # orbax / tensorstore raise many types for damaged files
            raise CheckpointError(f"{directory}: checkpoint of step {step} is unreadable "
                                  f"({_reason(e)})") from None
    if not steps:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    for s in sorted(steps, reverse=True):
        try:
            return read(s)
        except Exception as e:  # orbax / tensorstore raise many types for damaged files
            where = f"moved to {move_aside(s)}, " if move_aside else ""
            print(f"sfcrp: checkpoint of step {s} in {directory} is unreadable "
                  f"({_reason(e)}); {where}trying the previous one", file=sys.stderr, flush=True)
    raise CheckpointError(f"{directory}: no readable checkpoint (steps {listed} are all "
                          "damaged)")


def restore_params(directory: str | Path, shape, step: Optional[int] = None,
                   ema: bool = False):
    """(params, step): only the params (``ema``: the EMA params) of the TrainState saved at
    ``step`` (default latest) under ``directory``, restored into ``shape`` (a pytree of arrays
    or ShapeDtypeStructs, e.g. ``jax.eval_shape`` of the model init) on the default device;
    the optimiser state and the rest of the state are not read. ``ema`` must match the run
    (``*_train.ema``: without EMA its saved ``ema_params`` are empty). Without ``step`` a
    damaged checkpoint is skipped for the next older one (left in place); CheckpointError
    when none can be read or ``step`` is missing or damaged."""
    directory = Path(directory).absolute()
    # create=False: reading never makes the directory (a read-only manager says so in a warning)
    mngr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=False))
    try:
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        shape = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device),
                             shape)
        item = {"ema_params" if ema else "params": shape}

        def read(s: int):
            out = mngr.restore(int(s), args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
                item=item, restore_args=ocp.checkpoint_utils.construct_restore_args(item),
                partial_restore=True)))
            return next(iter(out.state.values())), int(s)

        return _restore_readable(directory, list(mngr.all_steps()), step, read)
    finally:
        mngr.close()


class Checkpointer:
    """``save(step, train_state, data_state)``, ``latest_step()``, ``restore(template)``."""

    def __init__(self, directory: str | Path, keep: int, async_save: bool = True):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, save_interval_steps=1, create=True,
            enable_async_checkpointing=async_save)
        self._mngr = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state, data_state: Any = None) -> None:
        """Start an (async) save of ``state`` and the JSON-able ``data_state`` at ``step``."""
        data = _encode_data_state(data_state)
        json.dumps(data)  # fail here, not in a background thread, on a non-JSON state
        self._mngr.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data)), force=True)

    def latest_step(self) -> Optional[int]:
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mngr.all_steps())

    def restore(self, template, step: Optional[int] = None, move_aside: bool = False):
        """(state, data_state) of ``step`` (default: the latest readable one), arrays placed
        like ``template``. Without ``step``, an unreadable checkpoint is skipped for the next
        older one (and moved out of the directory when ``move_aside``); raises
        CheckpointError when none is left."""
        return _restore_readable(self.directory, self.all_steps(), step,
                                lambda s: self._restore(template, s),
                                self._move_aside if move_aside else None)

    def _restore(self, template, step: int):
        out = self._mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(_abstract(template)), data=ocp.args.JsonRestore()))
        return out.state, _decode_data_state(out.data)

    def _move_aside(self, step: int) -> Path:
        """Move checkpoint ``step`` out of the manager's directory (kept for inspection)."""
        aside = self.directory.parent / "checkpoints.corrupt" / f"{step}.{uuid.uuid4().hex[:8]}"
        aside.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(self.directory / str(step)), str(aside))
        self._mngr.reload()
        return aside

    def check_fresh(self, resume: bool) -> None:
        """Refuse to start a new run over existing checkpoints unless resuming."""
        if not resume and self.latest_step() is not None:
            raise FileExistsError(
                f"{self.directory} already holds checkpoints (latest step {self.latest_step()});"
                f" resume it (--resume) or choose another run directory")

    def wait(self) -> None:
        self._mngr.wait_until_finished()

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()
