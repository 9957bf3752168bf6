"""The particles' landmark maps: shared between particles until one writes (copy on write)."""

from __future__ import annotations

import numpy as np

from backends.particle_maps import DEAD, ParticleMaps


def _maps_with(landmarks: int, particles: int = 4) -> ParticleMaps:
    maps = ParticleMaps(particles, chunk=4, capacity=2)
    everyone = np.arange(particles)
    for k in range(landmarks):
        maps.add(everyone, np.tile([float(k), 0.0], (particles, 1)), np.tile(np.eye(2), (particles, 1, 1)), 1.0)
    return maps


def test_a_resample_copies_no_landmark_and_a_write_copies_one_chunk() -> None:
    maps = _maps_with(10)  # 3 chunks per particle, 12 in all
    assert maps.chunks_in_use == 12
    maps.resample(np.array([2, 2, 2, 0]))
    assert maps.chunks_in_use == 6  # particles 0-2 share particle 2's chunks, 3 has 0's
    maps.write(np.array([1]), np.array([5]), means=np.array([[50.0, 5.0]]))
    assert maps.chunks_in_use == 7  # particle 1 got its own copy of the chunk of slot 5, no more
    means, _, _ = maps.gather(np.arange(4), np.full(4, 5))
    np.testing.assert_array_equal(means[:, 0], [5.0, 50.0, 5.0, 5.0])  # the others still see the old value
    np.testing.assert_array_equal(maps.gather(np.array([1]), np.array([4]))[0], [[4.0, 0.0]])  # its chunk's other slots


def test_every_slot_reads_back_through_resamples_and_additions() -> None:
    rng = np.random.default_rng(0)
    maps = _maps_with(3)
    truth = np.tile(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), (4, 1, 1))  # particle, slot, xy
    for _ in range(20):
        parents = rng.integers(0, 4, 4)
        maps.resample(parents)
        truth = truth[parents]
        particle, slot = int(rng.integers(0, 4)), int(rng.integers(0, truth.shape[1]))
        value = rng.normal(size=2)
        maps.write(np.array([particle]), np.array([slot]), means=value[None])
        truth[particle, slot] = value
        if rng.random() < 0.3:  # every particle maps a new landmark
            fresh = rng.normal(size=(4, 2))
            maps.add(np.arange(4), fresh, np.tile(np.eye(2), (4, 1, 1)), 1.0)
            truth = np.concatenate((truth, fresh[:, None]), axis=1)
    means, _, existence = maps.all_landmarks()
    np.testing.assert_allclose(means[:, : truth.shape[1]], truth)
    assert np.all(existence[:, truth.shape[1]:] == DEAD)  # slots past the end are empty
    assert maps.chunks_in_use <= 4 * -(-truth.shape[1] // maps.chunk)


def test_a_pair_listed_twice_in_one_write_gets_one_copy() -> None:
    maps = _maps_with(2, particles=2)
    maps.resample(np.array([0, 0]))
    maps.write(np.array([1, 1]), np.array([0, 1]), existence=np.array([-5.0, DEAD]))
    _, _, existence = maps.all_landmarks()
    assert existence[1, 0] == -5.0 and existence[1, 1] == DEAD and np.all(existence[0, :2] == 1.0)
    assert maps.chunks_in_use == 2
