"""``sfcrp data verify``: read every array of a store and check it against its index entry.

``verify_store`` loads each listed episode whole (every chunk is decoded), checks the shapes
against the index (frames, points, tracks, action dims, proprio, extras) and validates the
episode as a write would (dtypes, finiteness, value ranges; ``episode_checks``), then reads and
checks every derived array set. Problems are collected per episode, not raised.
"""
from __future__ import annotations

from typing import Callable, Iterable, Optional

from sfcrp_jax.data.episode_checks import check_derived, check_episode
from sfcrp_jax.data.store import DatasetReader, EpisodeInfo


def _index_mismatch(ep, info: EpisodeInfo) -> Optional[str]:
    got = {"n_frames": ep.points.shape[0], "n_points": ep.points.shape[1],
           "n_tracks": ep.tracks.shape[0],
           "action_dim": 0 if ep.action is None else ep.action.shape[1],
           "has_proprio": ep.proprio is not None, "extras": tuple(sorted(ep.extras))}
    want = {k: getattr(info, k) for k in got}
    want["extras"] = tuple(sorted(want["extras"]))
    bad = [f"{k} {got[k]} (index: {want[k]})" for k in got if got[k] != want[k]]
    return "arrays disagree with index.json: " + ", ".join(bad) if bad else None


def _reason(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]


def verify_episode(reader: DatasetReader, info: EpisodeInfo) -> list[str]:
    """Problems of one stored episode (empty when it reads back whole and valid)."""
    if reader.missing_episodes([info]):
        return ["episode directory is missing"]
    problems = []
    try:
        ep = reader.load(info)
    except Exception as e:  # damaged files surface as StoreError, or zarr's own errors
        return [_reason(e)]
    mismatch = _index_mismatch(ep, info)
    if mismatch:
        problems.append(mismatch)
    else:
        try:
            check_episode(ep, info.name)
        except Exception as e:
            problems.append(_reason(e))
    for key in info.derived:
        try:
            check_derived(reader.load_derived(info, key), f"{info.name} (derived {key!r})")
        except Exception as e:
            problems.append(f"derived {key!r}: {_reason(e)}")
    return problems


def verify_store(reader: DatasetReader,
                 progress: Optional[Callable[[Iterable, int], Iterable]] = None
                 ) -> dict[str, list[str]]:
    """{episode name: problems} of every damaged episode of ``reader`` (empty: all good)."""
    eps = reader.episodes
    out = {}
    for info in (progress(eps, len(eps)) if progress else eps):
        problems = verify_episode(reader, info)
        if problems:
            out[info.name] = problems
    return out
