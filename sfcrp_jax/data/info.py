"""The summary table of a dataset store that ``sfcrp data info`` prints (no jax import)."""
from __future__ import annotations

from collections import defaultdict

from sfcrp_jax.data.store import FORMAT, VERSION, DatasetReader


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in
                       enumerate(zip(r, widths))).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def info_text(reader: DatasetReader) -> str:
    """The summary ``sfcrp data info`` prints: one row per (task, embodiment) and a total."""
    groups: dict[tuple[str, str], list] = defaultdict(list)
    for e in reader.episodes:
        groups[(e.task_name, e.embodiment)].append(e)
    head = (f"{reader.root}: {FORMAT} v{VERSION}, {len(reader)} episodes, "
            f"{_size(reader.disk_bytes())} on disk")
    if not groups:
        return head + "\n(empty)"
    rows = [["task", "embodiment", "episodes", "frames", "points/frame", "tracks/episode",
             "settings", "splits", "derived"]]

    def row(name: str, emb: str, eps: list) -> list[str]:
        pts = sorted({e.n_points for e in eps})
        splits = defaultdict(int)
        for e in eps:
            splits[e.split] += 1
        derived = sorted({k for e in eps for k in e.derived})
        return [name, emb, str(len(eps)), str(sum(e.n_frames for e in eps)),
                str(pts[0]) if len(pts) == 1 else f"{pts[0]}-{pts[-1]}",
                f"{sum(e.n_tracks for e in eps) / len(eps):.0f}",
                ",".join(str(s) for s in sorted({e.setting for e in eps})),
                ",".join(f"{k}:{v}" for k, v in sorted(splits.items())),
                ",".join(derived) or "-"]

    for (task, emb), eps in sorted(groups.items()):
        rows.append(row(task, emb, eps))
    rows.append(row("total", "", reader.episodes))
    return head + "\n" + _table(rows)
