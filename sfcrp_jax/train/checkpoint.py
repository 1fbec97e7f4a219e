"""Orbax checkpoints of the train state plus the data-iterator state (JSON); params-only
restores for evaluation and deployment (``restore_params``).

Saves are asynchronous and atomic (orbax writes a temporary directory and renames it when
complete), the last ``keep`` are kept. The data-iterator state (grain's ``get_state()``) is
stored next to the arrays with ``JsonSave`` so ``--resume`` continues the exact data order.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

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


def restore_params(directory: str | Path, shape, step: Optional[int] = None,
                   ema: bool = False):
    """(params, step): only the params (``ema``: the EMA params) of the TrainState saved at
    ``step`` (default latest) under ``directory``, restored into ``shape`` (a pytree of arrays
    or ShapeDtypeStructs, e.g. ``jax.eval_shape`` of the model init) on the default device;
    the optimiser state and the rest of the state are not read. ``ema`` must match the run
    (``*_train.ema``: without EMA its saved ``ema_params`` are empty)."""
    directory = Path(directory).absolute()
    # create=False: reading never makes the directory (a read-only manager says so in a warning)
    mngr = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(create=False))
    try:
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"{directory}: no checkpoint")
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        shape = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device),
                             shape)
        item = {"ema_params" if ema else "params": shape}
        out = mngr.restore(int(step), args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
            item=item, restore_args=ocp.checkpoint_utils.construct_restore_args(item),
            partial_restore=True)))
        return next(iter(out.state.values())), int(step)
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

    def restore(self, template, step: Optional[int] = None):
        """(state, data_state) of ``step`` (default latest), arrays placed like ``template``."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        out = self._mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(_abstract(template)), data=ocp.args.JsonRestore()))
        return out.state, _decode_data_state(out.data)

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
