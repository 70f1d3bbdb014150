"""Which image pairs to match: the paper's session-aware selection, linear in the number of images.

For a catalog with sessions (numbered in time order) and one primary image per session, the pairs are

* every pair inside a session;
* each primary with the primaries of the previous and next ``session_window`` sessions;
* each secondary with every image of the previous and next ``secondary_window`` sessions;
* up to ``global_primaries`` primaries spread uniformly over time, each with every primary (long-range links
  that stop drift and join far-apart seasons): those of the sessions whose rank in time is a multiple of a
  power-of-two stride, the smallest stride that picks no more than ``global_primaries``
  (:func:`global_primary_ranks`). Appending sessions keeps the pick or halves it (the stride only doubles),
  so a re-run after new photos selects, between two earlier photos, only pairs the earlier run selected too:
  it matches the new photos' pairs and nothing else. A uniform ``linspace`` pick moved with every session and
  always made the newest primary a hub, so adding 3 photos to 10,070 matched 2891 pairs instead of 81.

With a bounded number of images per session every rule adds O(1) pairs per image, so the total grows linearly
(the paper's Sec. 4.1). ``exhaustive=True`` gives all N(N-1)/2 pairs for small sets. Windows count sessions
that have images, not session numbers, so gaps in the numbering do not shrink them.

Catalogs without session labels get them from time gaps (:func:`sessions_from_time_gaps`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..options import require


@dataclass
class PairOptions:
    """Pair-selection settings (counts are in sessions / images; see the module docstring)."""

    session_window: int = 20
    secondary_window: int = 4
    global_primaries: int = 25
    exhaustive: bool = False

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        for name in ("session_window", "secondary_window", "global_primaries"):
            require(getattr(self, name) >= 0, self, name, "a count >= 0")


def sessions_from_time_gaps(times: pd.Series, gap_s: float = 3600.0) -> np.ndarray:
    """Session numbers (0-based, in time order) from capture times: a new session after a gap > ``gap_s``.

    Gaps are total seconds between consecutive shots, so a gap across midnight or across days counts in full.
    Returns an int64 array aligned with ``times``.
    """
    t = pd.Series(pd.to_datetime(times, utc=True))
    secs = (t - pd.Timestamp("1970-01-01", tz="UTC")).dt.total_seconds().to_numpy()
    order = np.argsort(secs, kind="stable")
    new = np.r_[True, np.diff(secs[order]) > gap_s]
    sess_sorted = np.cumsum(new) - 1
    out = np.empty(len(t), dtype=np.int64)
    out[order] = sess_sorted
    return out


def global_primary_ranks(n_sessions: int, global_primaries: int) -> np.ndarray:
    """Ranks (0-based, in time order) of the sessions whose primaries are matched with every primary.

    Every ``stride``-th session from the first, with ``stride`` the smallest power of two that picks at most
    ``global_primaries`` of them: between ``global_primaries / 2`` and ``global_primaries`` hubs, all of them
    when there are that few sessions. The pick depends only on the count, and growing the count keeps it or
    keeps every other hub, so it is stable under appending sessions.

    Examples
    --------
    >>> global_primary_ranks(10, 4).tolist()
    [0, 4, 8]
    >>> global_primary_ranks(3, 4).tolist()
    [0, 1, 2]
    """
    if global_primaries <= 0 or n_sessions < 2:
        return np.zeros(0, dtype=np.int64)
    stride = 1
    while -(-n_sessions // stride) > global_primaries:
        stride *= 2
    return np.arange(0, n_sessions, stride, dtype=np.int64)


def _canonical(pairs: list[np.ndarray]) -> np.ndarray:
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    p = np.concatenate([np.asarray(x, dtype=np.int64).reshape(-1, 2) for x in pairs])
    p = p[p[:, 0] != p[:, 1]]
    p = np.sort(p, axis=1)
    if len(p) == 0:
        return p
    # one int64 key per pair, sorted: far faster than np.unique(axis=0) on millions of rows, the same order
    lo, span = int(p.min()), int(p.max() - p.min()) + 1
    if span > 3_000_000_000:  # keys would overflow int64
        return np.unique(p, axis=0)
    key = np.sort((p[:, 0] - lo) * span + (p[:, 1] - lo))
    key = key[np.r_[True, np.diff(key) != 0]]
    return np.stack([key // span + lo, key % span + lo], axis=1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack(np.meshgrid(a, b, indexing="ij"), axis=-1).reshape(-1, 2)


def pairs_for_sessions(catalog: pd.DataFrame, session_window: int = PairOptions.session_window,
                       secondary_window: int = PairOptions.secondary_window,
                       global_primaries: int = PairOptions.global_primaries, exhaustive: bool = False) -> np.ndarray:
    """The session-aware pair list of a catalog (a pure function of its rows).

    Parameters
    ----------
    catalog : DataFrame
        Needs ``image_id``, ``session`` and ``is_primary`` (a session without a primary uses its first row).
    session_window, secondary_window, global_primaries : int
        See the module docstring.
    exhaustive : bool
        All pairs instead.

    Returns
    -------
    ndarray of int64, shape (M, 2)
        Unique ``image_id`` pairs with ``id1 < id2``, sorted.
    """
    ids = catalog["image_id"].to_numpy(np.int64)
    if exhaustive:
        i, j = np.triu_indices(len(ids), k=1)
        return _canonical([np.stack([ids[i], ids[j]], axis=1)])
    session = catalog["session"].to_numpy(np.int64)
    primary = catalog["is_primary"].to_numpy(bool).copy()
    # one stable sort instead of a mask per session (that was O(N x sessions): 8 s at 100k photos)
    order = np.argsort(session, kind="stable")
    sessions, starts = np.unique(session[order], return_index=True)
    members = np.split(ids[order], starts[1:])
    is_prim = np.split(primary[order], starts[1:])
    prim_of = []
    for r in range(len(sessions)):
        p = members[r][is_prim[r]]
        prim_of.append(p if len(p) else members[r][:1])
    seconds = [np.setdiff1d(members[r], prim_of[r]) for r in range(len(sessions))]
    out: list[np.ndarray] = []
    n_s = len(sessions)
    for r in range(n_s):
        m = members[r]
        if len(m) > 1:
            i, j = np.triu_indices(len(m), k=1)
            out.append(np.stack([m[i], m[j]], axis=1))
        # forward windows only: each unordered pair is produced once and the backward one is symmetric
        hi = min(n_s, r + session_window + 1)
        if hi > r + 1:
            out.append(_cross(prim_of[r], np.concatenate(prim_of[r + 1:hi])))
        lo, hi = max(0, r - secondary_window), min(n_s, r + secondary_window + 1)
        near = [members[q] for q in range(lo, hi) if q != r]
        if len(seconds[r]) and near:
            out.append(_cross(seconds[r], np.concatenate(near)))
    all_prim = np.concatenate(prim_of) if prim_of else np.zeros(0, np.int64)
    pick = global_primary_ranks(len(all_prim), global_primaries)
    if len(pick):
        out.append(_cross(all_prim[pick], all_prim))
    return _canonical(out)


def matching_order(pairs: np.ndarray) -> np.ndarray:
    """Indices that put ``pairs`` (K, 2 non-negative ids) in the order COLMAP should match them: grouped by
    the endpoint with fewer pairs (ties: the smaller id), then by the other endpoint.

    COLMAP matches imported pairs in blocks and keeps the descriptors of about a block's worth of images
    (``ImportedPairingOptions.block_size``, 1225) in an LRU cache. In id order a global primary's row runs
    through every primary, so once there are more primaries than the cache holds each such row reads them all
    from the database again (at 10k photos matching took 0.033 s a pair against 0.021 s at 2.5k). Grouped by
    the rarer endpoint, each photo's pairs come together and the few images in many pairs stay cached.
    """
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    if not len(pairs):
        return np.zeros(0, np.int64)
    a, b = pairs[:, 0], pairs[:, 1]
    degree = np.bincount(pairs.ravel())
    swap = (degree[b] < degree[a]) | ((degree[b] == degree[a]) & (b < a))
    return np.lexsort((np.where(swap, a, b), np.where(swap, b, a)))


def pairs_for_baseline(catalog: pd.DataFrame, strategy: str) -> np.ndarray:
    """Extra pairs a baseline strategy needs beyond :func:`pairs_for_sessions`.

    ``all-to-one`` needs every primary with the first session's primary. ``sequential`` links each primary
    to the last session that registered, which the session window of :func:`pairs_for_sessions` already
    covers (a run of more failed sessions than the window leaves the rest unregistered, as in the paper), so
    it needs none. Secondaries go to their own primary, which the in-session pairs cover.
    """
    if strategy == "sequential":
        return np.zeros((0, 2), dtype=np.int64)
    if strategy != "all-to-one":
        raise ValueError(f"unknown baseline strategy {strategy!r} (all-to-one or sequential)")
    prim = primaries_by_session(catalog)
    return _canonical([_cross(prim[:1], prim[1:])])


def primaries_by_session(catalog: pd.DataFrame) -> np.ndarray:
    """One primary image_id per session, in session order (a session without one uses its first row)."""
    first = catalog.sort_values(["session", "is_primary"], ascending=[True, False], kind="stable")
    return first.groupby("session", sort=True)["image_id"].first().to_numpy(np.int64)


def pair_fraction(n_pairs: int, n_images: int) -> float:
    """``n_pairs`` as a fraction of all N(N-1)/2 pairs."""
    total = n_images * (n_images - 1) / 2
    return float(n_pairs / total) if total else 0.0
