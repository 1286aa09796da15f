"""Sampling patterns: keys, echo groups, the bounded cache, density weights on disk, the table provider."""

from __future__ import annotations

import numpy as np
import pytest

from smarttrack.pipelines.density import pipe_menon_dcf, radial_dcf
from smarttrack.pipelines.patterns import (
    DcfDiskCache,
    PatternCache,
    pattern_key,
    spoke_points,
)
from smarttrack.protocol.trajectory import radial_trajectory
from smarttrack.simulation.sequence import small_header

N = 64  # working samples of the small header (128 raw, oversampling 2)


def _cache(capacity=8, disk=None, method="radial"):
    if method == "radial":

        def dcf(k, angles, centers):
            return radial_dcf(angles, centers, N)
    else:

        def dcf(k, angles, centers):
            return pipe_menon_dcf(k, (N, N))

    return PatternCache(N, 2, (N, N), 8.46, dcf, capacity=capacity, disk=disk)


def _spokes(seed, n_echoes=4, centers=(64.0, 64.0, 64.0, 64.0), p=8):
    angles = np.random.default_rng(seed).uniform(0, 2 * np.pi, p)
    return angles, np.repeat(np.asarray(centers)[:n_echoes, None], p, axis=1), np.arange(p)


def test_spoke_points_are_radial_trajectory_at_any_centre():
    angles = np.array([0.2, 2.0])
    np.testing.assert_allclose(spoke_points(angles, np.array([32.0, 32.0]), 64), radial_trajectory(angles, 64, 32))
    k = spoke_points(angles, np.array([32.5, 31.0]), 64)
    assert k[0, 32] @ k[0, 32] == pytest.approx((0.5 / 64) ** 2)  # k = 0 half a sample before sample 32
    np.testing.assert_allclose(k[1, 31], 0.0, atol=1e-15)


def test_pattern_key_is_the_spokes_rounded_and_their_order():
    angles, centers, tr = _spokes(0)
    assert pattern_key(angles, centers, tr) == pattern_key(angles + 1e-9, centers - 1e-5, tr)
    assert pattern_key(angles, centers, tr) != pattern_key(angles + 1e-4, centers, tr)
    assert pattern_key(angles, centers, tr) != pattern_key(angles, centers + 0.5, tr)
    assert pattern_key(angles, centers, tr) != pattern_key(angles, centers, tr[::-1])
    zero = np.zeros(3)
    assert pattern_key(zero, np.zeros((1, 3)), tr[:3]) == pattern_key(-zero, -np.zeros((1, 3)), tr[:3])


def test_pattern_cache_builds_once_and_evicts_the_least_recently_used():
    cache = _cache(capacity=2)
    a, b, c = (_spokes(s) for s in range(3))
    pa = cache.get(*a)
    assert cache.get(*a) is pa and cache.counters["hits"] == 1
    cache.get(*b)
    cache.get(*a)  # a is now the most recent
    cache.get(*c)  # evicts b
    assert len(cache) == 2 and cache.counters["evictions"] == 1
    assert cache.get(*a) is pa
    assert cache.counters["misses"] == 3
    cache.get(*b)
    assert cache.counters["misses"] == 4


def test_pattern_groups_echoes_by_their_points():
    cache = _cache()
    # Bipolar: the reversed echoes one raw sample (half a working sample) off centre.
    pattern = cache.get(*_spokes(1, centers=(64.0, 65.0, 64.0, 65.0)))
    assert [g.echoes for g in pattern.groups] == [(0, 2), (1, 3)]
    assert pattern.echo_group.tolist() == [0, 1, 0, 1]
    assert pattern.groups[1].centers[0] == 32.5 and pattern.groups[0].contiguous is None
    assert pattern.dcf.shape == (4, 8, N)
    np.testing.assert_array_equal(pattern.dcf[3], pattern.groups[1].dcf)
    # The off-centre group reaches k = -32.5 / 64: beyond the grid's 0.5, weighted zero; nothing else is.
    assert pattern.groups[1].dcf[:, 0].max() == 0 and pattern.groups[1].dcf[:, 1:].min() > 0
    assert pattern.groups[0].dcf.min() > 0
    single = cache.get(*_spokes(1))
    assert len(single.groups) == 1 and single.groups[0].contiguous == slice(0, 4)
    assert not single.dcf.flags.writeable


def test_pattern_memo_builds_once():
    pattern = _cache().get(*_spokes(2))
    calls = []
    for _ in range(3):
        pattern.memo("thing", lambda: calls.append(1) or len(calls))
    assert calls == [1] and pattern.memo("thing", lambda: 0) == 1


def test_dcf_disk_cache_reads_back_only_the_same_weights(tmp_path):
    header = small_header()
    disk = DcfDiskCache(tmp_path, header, "pipe_menon|n_iter=30")
    spokes = _spokes(3, centers=(64.0, 65.0, 64.0, 65.0))
    first = _cache(disk=disk, method="pipe_menon")
    w = first.get(*spokes).dcf.copy()
    assert first.counters["dcf_disk_writes"] == 1 and len(list(tmp_path.glob("*.npy"))) == 1
    again = _cache(disk=DcfDiskCache(tmp_path, header, "pipe_menon|n_iter=30"), method="pipe_menon")
    np.testing.assert_array_equal(again.get(*spokes).dcf, w)
    assert again.counters["dcf_disk_hits"] == 1 and again.counters["dcf_computed"] == 0
    other = _cache(disk=DcfDiskCache(tmp_path, header, "pipe_menon|n_iter=10"), method="pipe_menon")
    other.get(*spokes)
    assert other.counters["dcf_disk_hits"] == 0 and len(list(tmp_path.glob("*.npy"))) == 2
    # A damaged file is ignored (and recomputed), not trusted.
    for path in tmp_path.glob("*.npy"):
        path.write_bytes(b"not an array")
    broken = _cache(disk=DcfDiskCache(tmp_path, header, "pipe_menon|n_iter=30"), method="pipe_menon")
    np.testing.assert_allclose(broken.get(*spokes).dcf, w)
    assert broken.counters["dcf_disk_hits"] == 0 and broken.counters["dcf_computed"] == 1


def test_pattern_cache_refines_first_sight_weights_when_a_pattern_repeats():
    def precise(k, angles, centers):
        return np.full(k.shape[:2], 2.0, np.float32)

    def cheap(k, angles, centers):
        return np.full(k.shape[:2], 1.0, np.float32)

    cache = PatternCache(N, 2, (N, N), 8.46, precise, first_sight=cheap, capacity=4)
    spokes = _spokes(4)
    pattern = cache.get(*spokes)
    assert not pattern.precise and pattern.dcf.max() == 1.0
    assert cache.get(*spokes) is pattern and pattern.precise and pattern.dcf.max() == 2.0
    assert cache.counters["dcf_first_sight"] == 1 and cache.counters["dcf_refined"] == 1
    warm = cache.get(*_spokes(5), precise=True)  # the configure-time warm-up: precise at once
    assert warm.precise and cache.counters["dcf_computed"] == 2
