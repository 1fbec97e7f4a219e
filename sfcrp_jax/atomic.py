"""Text files written whole or not at all: a temporary file beside the target, then a rename
(``os.replace`` is atomic on one filesystem), so a reader or a killed writer never sees half a
file. Used for every JSON / YAML / JSONL the runs write; binary writers that pick their format
by suffix (``np.savez``, ``savefig``) keep their own temporary names."""
from __future__ import annotations

import os
from pathlib import Path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """``path`` holds ``text`` (via ``path.tmp``, then rename) or is left as it was."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
