"""Run metrics: JSON lines plus TensorBoard event files, written by process 0 only."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping

import jax
import numpy as np

from sfcrp_jax.atomic import write_text


def to_scalars(metrics: Mapping) -> dict:
    """Python floats of scalar metrics (arrays of size 1, numpy or jax)."""
    return {k: float(np.asarray(v)) for k, v in metrics.items()}


def mean_metrics(history: list[Mapping]) -> dict:
    """Mean of each key over a list of fetched metric dicts."""
    keys = history[0].keys()
    return {k: float(np.mean([float(h[k]) for h in history])) for k in keys}


class MetricsWriter:
    """``write(step, metrics, prefix)`` appends ``{"step", "split", ...}`` to
    ``workdir/metrics.jsonl`` and adds ``prefix/key`` scalars to ``workdir/tb``."""

    def __init__(self, workdir: str | Path, enabled: bool | None = None,
                 resume_step: int | None = None):
        """``resume_step``: drop earlier records past this step (work lost since the restored
        checkpoint; 0 for a fresh run: all of them), so the JSONL has each step once. A line
        torn by a kill mid-write is dropped too."""
        self.enabled = jax.process_index() == 0 if enabled is None else enabled
        self.path = Path(workdir) / "metrics.jsonl"
        self._tb = None
        if self.enabled:
            from tensorboardX import SummaryWriter

            self.path.parent.mkdir(parents=True, exist_ok=True)
            if resume_step is not None and self.path.exists():
                self._truncate(resume_step)
            self._file = open(self.path, "a", encoding="utf-8")
            self._tb = SummaryWriter(logdir=str(Path(workdir) / "tb"))

    def _truncate(self, step: int) -> None:
        keep = [line for line, rec in _records(self.path) if rec["step"] <= step]
        write_text(self.path, "".join(line + "\n" for line in keep))

    def write(self, step: int, metrics: Mapping[str, float], prefix: str = "train") -> None:
        if not self.enabled:
            return
        clean = {k: (v if math.isfinite(v) else str(v)) for k, v in metrics.items()}
        self._file.write(json.dumps({"step": int(step), "split": prefix, **clean}) + "\n")
        self._file.flush()
        for k, v in metrics.items():
            self._tb.add_scalar(f"{prefix}/{k}", v, int(step))

    def close(self) -> None:
        if self.enabled:
            self._file.close()
            self._tb.close()
            self.enabled = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _records(path: Path) -> list[tuple[str, dict]]:
    """(line, record) of every whole record of a metrics file; a torn line (a kill mid-write)
    or other unparsable text is skipped."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and isinstance(rec.get("step"), int):
            out.append((line, rec))
    return out


def read_metrics(workdir: str | Path) -> list[dict]:
    """All whole records of ``workdir/metrics.jsonl`` (for tests and analysis)."""
    return [rec for _, rec in _records(Path(workdir) / "metrics.jsonl")]
