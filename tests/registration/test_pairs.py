"""Session-aware pair selection: exact counts on a small catalog, linear growth, time-gap sessions."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ptl_core.registration.pairs import (
    global_primary_ranks,
    matching_order,
    pair_fraction,
    pairs_for_baseline,
    pairs_for_sessions,
    primaries_by_session,
    sessions_from_time_gaps,
)


def catalog(n_sessions: int, per_session: int, start_id: int = 0) -> pd.DataFrame:
    rows = []
    for s in range(n_sessions):
        for k in range(per_session):
            rows.append({"image_id": start_id + len(rows), "session": s, "is_primary": k == 0})
    return pd.DataFrame(rows)


def as_set(p: np.ndarray) -> set[tuple[int, int]]:
    return {(int(a), int(b)) for a, b in p}


def test_counts_match_the_rules():
    cat = catalog(6, 2)  # primaries 0,2,4,...; secondaries 1,3,5,...
    p = pairs_for_sessions(cat, session_window=2, secondary_window=1, global_primaries=0)
    # 6 in-session + 9 primary-primary (gaps 1 and 2) + 10 secondary-primary + 5 secondary-secondary
    assert len(p) == 30
    s = as_set(p)
    assert (0, 4) in s and (0, 6) not in s  # primaries 2 sessions apart yes, 3 no
    assert (1, 2) in s and (1, 4) not in s  # secondary with the next session's images only
    assert (p[:, 0] < p[:, 1]).all() and len(s) == len(p)
    g = pairs_for_sessions(cat, session_window=2, secondary_window=1, global_primaries=2)
    # + the primaries of session ranks 0 and 4 (stride 4: 6 sessions, at most 2 hubs) with every primary:
    # 0-6, 0-8, 0-10 and 2-8 (4-8, 6-8 and 8-10 are in the window already)
    assert len(g) == 34
    assert {(0, 6), (0, 8), (0, 10), (2, 8)} <= as_set(g) and (2, 10) not in as_set(g)


def test_global_hubs_are_a_power_of_two_stride_at_most_the_count():
    assert global_primary_ranks(10, 4).tolist() == [0, 4, 8]
    assert global_primary_ranks(3, 4).tolist() == [0, 1, 2]  # fewer sessions than hubs: all of them
    assert global_primary_ranks(5, 0).tolist() == [] and global_primary_ranks(1, 25).tolist() == []
    for n in (2, 25, 26, 51, 2857, 28585):
        r = global_primary_ranks(n, 25)
        assert 12 < len(r) <= 25 or len(r) == n, (n, len(r))


def test_appending_sessions_selects_no_new_pair_between_two_earlier_photos():
    # a re-run after new photos matches only the new photos' pairs: between two earlier photos the selection
    # is the earlier one or a subset, for every count (hubs crossing a power of two included)
    for n in (6, 24, 25, 26, 50, 51, 100):
        before = as_set(pairs_for_sessions(catalog(n, 3)))
        old = set(range(3 * n))
        for extra in (1, 3, 40):
            now = as_set(pairs_for_sessions(catalog(n + extra, 3)))
            assert not {p for p in now if p[0] in old and p[1] in old} - before, (n, extra)
    # inserting an older session shifts every rank after it, and with them the hubs: the re-run leaves those
    # pairs out (``register``), so this is what it has to handle
    cat = catalog(30, 3)
    later = cat[cat["session"] > 0]
    old = set(later["image_id"])
    before = as_set(pairs_for_sessions(later))
    assert {p for p in as_set(pairs_for_sessions(cat)) if p[0] in old and p[1] in old} - before


def test_exhaustive_and_fraction():
    cat = catalog(5, 3)
    p = pairs_for_sessions(cat, exhaustive=True)
    assert len(p) == 15 * 14 // 2
    assert pair_fraction(len(p), 15) == 1.0


def test_pairs_per_image_stay_flat_as_the_catalog_grows():
    per_image = []
    for n_sessions in (100, 200, 400, 800):
        cat = catalog(n_sessions, 4)
        per_image.append(len(pairs_for_sessions(cat)) / len(cat))
    # linear: pairs per image approach a constant (1.5 in-session + 5 primary window + 15 secondary
    # window + 6.25 global per image with 4 images a session) instead of growing with N
    assert per_image == sorted(per_image) and per_image[-1] < 28.0, per_image
    assert per_image[-1] / per_image[-2] < 1.03, per_image
    assert pair_fraction(len(pairs_for_sessions(catalog(800, 4))), 3200) < 0.02


def test_windows_count_existing_sessions_and_missing_primaries():
    cat = catalog(4, 2)
    cat["session"] = cat["session"].map({0: 0, 1: 7, 2: 20, 3: 21})  # gaps in the numbering
    cat.loc[cat["session"] == 7, "is_primary"] = False  # a session without a primary uses its first image
    p = as_set(pairs_for_sessions(cat, session_window=1, secondary_window=0, global_primaries=0))
    assert (0, 2) in p and (2, 4) in p and (4, 6) in p
    assert primaries_by_session(cat).tolist() == [0, 2, 4, 6]


def test_baseline_pairs():
    cat = catalog(30, 2)
    a2o = as_set(pairs_for_baseline(cat, "all-to-one"))
    assert len(a2o) == 29 and (0, 58) in a2o
    assert len(pairs_for_baseline(cat, "sequential")) == 0


def test_sessions_from_time_gaps_across_days():
    t = pd.to_datetime(["2024-01-01 23:50", "2024-01-02 00:05", "2024-01-02 10:00", "2024-03-01 10:00",
                        "2024-03-01 10:01", "2024-01-01 23:40"], utc=True)
    s = sessions_from_time_gaps(pd.Series(t), gap_s=3600)
    # 23:40, 23:50, 00:05 are one session across midnight; order of rows does not matter
    assert s.tolist() == [0, 0, 1, 2, 2, 0]


def lru_loads(pairs: np.ndarray, block: int, cache: int) -> int:
    """Descriptor loads of COLMAP's imported-pairs matcher: blocks of ``block`` pairs, an LRU of ``cache``
    images (``FeatureMatcherCache``), each block's images touched in pair order."""
    from collections import OrderedDict

    lru: OrderedDict[int, None] = OrderedDict()
    loads = 0
    for i, j in pairs.tolist():
        for im in (i, j):
            if im in lru:
                lru.move_to_end(im)
            else:
                loads += 1
                lru[im] = None
                if len(lru) > cache:
                    lru.popitem(last=False)
    return loads


def test_matching_order_keeps_colmaps_descriptor_cache_warm():
    cat = catalog(900, 3)  # 2700 photos, 900 primaries: more than the cache below holds
    pairs = pairs_for_sessions(cat)
    order = matching_order(pairs)
    assert sorted(order.tolist()) == list(range(len(pairs)))  # a permutation: the same pairs
    ordered = pairs[order]
    # every photo's pairs with the busy global primaries come together, under the photo
    degree = np.bincount(pairs.ravel())
    key = np.where(degree[ordered[:, 1]] < degree[ordered[:, 0]], ordered[:, 1], ordered[:, 0])
    assert (np.diff(key) >= 0).all()
    # in id order each global primary's row reaches all 900 primaries; grouped, each photo is read about once
    before, after = lru_loads(pairs, 400, 400), lru_loads(ordered, 400, 400)
    assert after < 1.2 * len(cat) < 2 * len(cat) < before
    assert matching_order(np.zeros((0, 2), np.int64)).size == 0
